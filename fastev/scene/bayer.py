"""The RGGB colour filter array of a colour event camera: which colour channel each pixel sees.

One definition for the simulator (whose intensity a pixel's events follow) and the trainer (which
rendered channel the event loss compares with them). It is EventNeRF's (nerf_sample_ray_split.py,
``color_mask``): R at (even row, even column), G at (even, odd) and (odd, even), B at (odd, odd),
rows and columns counted from 0 at the top-left pixel.
"""

from __future__ import annotations

__all__ = ["CHANNEL_NAMES", "layout_channels", "bayer_channel"]

#: names of the channels of a colour scene's renders and ground truth, in array order
CHANNEL_NAMES = ("R", "G", "B")


def layout_channels(color: str) -> int:
    """Channels a field of a scene with this colour layout renders: 1 (mono), 3 (bayer_rggb)."""
    return 3 if color == "bayer_rggb" else 1


def bayer_channel(y, x):
    """Channel (0 R, 1 G, 2 B) each pixel sees through the RGGB mosaic.

    Args:
        y: [...] integer rows (numpy array or torch tensor, >= 0).
        x: [...] integer columns, the same shape.

    Returns:
        [...] the channel index, of y's type and integer dtype.

    >>> import numpy as np
    >>> bayer_channel(np.array([0, 0, 1, 1]), np.array([0, 1, 0, 1])).tolist()
    [0, 1, 1, 2]
    """
    return (y % 2) + (x % 2)
