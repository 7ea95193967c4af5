"""HDF5 access shared by the h5 readers: clear errors for missing packages, filters and datasets.

h5py is an optional dependency (extra ``h5``). ``hdf5plugin`` (same extra) registers the
compression filters (Blosc, Zstd, LZ4, ...) that DSEC's files use; it is imported when present.
A dataset whose filter is not registered raises MissingDependencyError naming hdf5plugin.
"""

from __future__ import annotations

import contextlib
import importlib
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ...errors import InputError
from .base import MissingDependencyError

__all__ = ["open_h5", "read_dataset", "check_filters", "H5_SUFFIXES"]

H5_SUFFIXES = (".h5", ".hdf5", ".hdf")
#: filters that HDF5 itself provides (deflate, shuffle, fletcher32, szip, nbit, scaleoffset) and h5py's lzf
_BUILTIN_FILTERS = {1, 2, 3, 4, 5, 6, 32000}
_PLUGIN_NAMES = {32001: "Blosc", 32004: "LZ4", 32008: "Bitshuffle", 32015: "Zstd", 32026: "Blosc2"}


def _h5py():
    try:
        h5py = importlib.import_module("h5py")
    except ModuleNotFoundError:
        raise MissingDependencyError(
            "reading HDF5 event files needs h5py: pip install 'fastev[h5]' (or pip install h5py hdf5plugin)"
        ) from None
    with contextlib.suppress(ModuleNotFoundError):
        importlib.import_module("hdf5plugin")
    return h5py


@contextlib.contextmanager
def open_h5(path: Path) -> Iterator:
    """Open ``path`` read-only; a missing, truncated or non-HDF5 file is an InputError."""
    h5py = _h5py()
    if not path.is_file():
        raise InputError(path, "file", "an existing HDF5 file", "no such file")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise InputError(path, "file", "a readable HDF5 file (truncated or corrupt?)", str(e).splitlines()[0]) from None
    try:
        yield f
    finally:
        f.close()


def check_filters(ds, where: Path, name: str) -> None:
    """Raise MissingDependencyError if dataset ``ds`` is compressed with a filter HDF5 cannot load."""
    h5py = _h5py()
    plist = ds.id.get_create_plist()
    for i in range(plist.get_nfilters()):
        fid = int(plist.get_filter(i)[0])
        if fid not in _BUILTIN_FILTERS and not h5py.h5z.filter_avail(fid):
            label = _PLUGIN_NAMES.get(fid, f"HDF5 filter {fid}")
            raise MissingDependencyError(
                f"{where}: dataset {name} is {label}-compressed; reading it needs the "
                "hdf5plugin package: pip install hdf5plugin (or 'fastev[h5]')"
            )


def read_dataset(f, name: str, where: Path, ndim: int | None = None) -> np.ndarray:
    """The whole dataset ``name`` of open file ``f`` as an array; errors name the file and dataset."""
    h5py = _h5py()
    if name not in f:
        raise InputError(where, name, "an HDF5 dataset of that name", f"top-level keys {sorted(f.keys())}")
    ds = f[name]
    if not isinstance(ds, h5py.Dataset):
        raise InputError(where, name, "an HDF5 dataset", f"a group with keys {sorted(ds.keys())}")
    if ndim is not None and ds.ndim != ndim:
        raise InputError(where, name, f"a {ndim}-D dataset", f"shape {ds.shape}")
    check_filters(ds, where, name)
    try:
        return ds[()]
    except OSError as e:
        raise InputError(where, name, "readable data (truncated or corrupt file?)", str(e).splitlines()[0]) from None
