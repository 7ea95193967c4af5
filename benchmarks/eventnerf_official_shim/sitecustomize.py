"""Compatibility shim for EventNeRF's released code, outside its files: benchmarks/eventnerf_official.py
puts this folder first on PYTHONPATH of the processes it starts (torch.multiprocessing's spawned
workers inherit it), so Python runs this module at start-up in each of them.

EventNeRF's utils.py calls ``matplotlib.cm.get_cmap``, which matplotlib 3.9 removed; the registry
``matplotlib.colormaps`` holds the same colormaps. Nothing else is changed. A ``sitecustomize`` that
this one hides on sys.path (an interpreter's own) is run after it.
"""

import importlib.machinery
import importlib.util
import os
import sys

try:
    import matplotlib
    import matplotlib.cm

    def _get_cmap(name=None, lut=None):
        cmap = matplotlib.colormaps.get_cmap(name)
        return cmap if lut is None else cmap.resampled(lut)

    if not hasattr(matplotlib.cm, "get_cmap"):
        matplotlib.cm.get_cmap = _get_cmap
except ImportError:  # EventNeRF's own import of matplotlib then says what is missing
    pass

_here = os.path.dirname(os.path.abspath(__file__))
_others = [p for p in sys.path if os.path.abspath(p or ".") != _here]
_spec = importlib.machinery.PathFinder.find_spec("sitecustomize", _others)
if _spec is not None and _spec.loader is not None:
    _spec.loader.exec_module(importlib.util.module_from_spec(_spec))
