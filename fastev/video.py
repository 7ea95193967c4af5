"""Videos browsers play: H.264 (yuv420p) mp4 through imageio's ffmpeg (the optional extra ``video``).

OpenCV's own mp4 writer gives MPEG-4 Part 2 ('mp4v'), which browsers do not play; imageio-ffmpeg
ships an ffmpeg binary with libx264, so the same file plays everywhere.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import MissingDependencyError
from .io_utils import atomic_path

__all__ = ["video_available", "require_video", "write_video", "VIDEO_EXTRA"]

VIDEO_EXTRA = "pip install 'fastev[video]' (imageio with imageio-ffmpeg)"


def video_available() -> bool:
    """Whether imageio and its ffmpeg binary are installed.

    Returns:
        True when :func:`write_video` can run (the ``video`` extra is installed).
    """
    try:
        import imageio.v2  # noqa: F401
        import imageio_ffmpeg

        imageio_ffmpeg.get_ffmpeg_exe()
    except (ImportError, RuntimeError):
        return False
    return True


def require_video(what: str) -> None:
    """A MissingDependencyError naming ``what`` and the extra to install, unless video can be written.

    Args:
        what: what needs the video, named in the error (e.g. ``"writing a video"``).

    Raises:
        MissingDependencyError: naming ``what`` and ``VIDEO_EXTRA``, without the ``video`` extra.
    """
    if not video_available():
        raise MissingDependencyError(f"{what} needs imageio and imageio-ffmpeg: {VIDEO_EXTRA}")


def write_video(path: str | Path, frames: list[np.ndarray], fps: int) -> Path:
    """Write ``frames`` ([H, W, 3] uint8 BGR each, as OpenCV holds images) as an H.264 mp4, atomically.

    Odd widths or heights are padded by one black row / column (yuv420p needs even sizes).

    Args:
        path: the .mp4 to write.
        frames: at least one frame, all of one size.
        fps: frames per second (> 0).

    Returns:
        ``path``, as a Path.

    Raises:
        MissingDependencyError: without the ``video`` extra.
        OSError: if ffmpeg fails.
        ValueError: for no frames, or frames of different sizes.
    """
    require_video("writing a video")
    import imageio.v2 as imageio

    if not frames:
        raise ValueError("write_video: no frames")
    h, w = frames[0].shape[:2]
    pad = ((0, h % 2), (0, w % 2), (0, 0))
    path = Path(path)
    with atomic_path(path) as tmp:
        try:
            writer = imageio.get_writer(
                str(tmp),
                format="FFMPEG",
                mode="I",
                fps=fps,
                codec="libx264",
                pixelformat="yuv420p",
                macro_block_size=1,
                ffmpeg_log_level="error",
            )
            with writer:
                for f in frames:
                    if f.shape[:2] != (h, w):
                        raise ValueError(f"write_video: frame of {f.shape[1]} x {f.shape[0]} among {w} x {h} frames")
                    writer.append_data(np.ascontiguousarray(np.pad(f, pad)[..., ::-1]))
        except (OSError, RuntimeError) as e:
            raise OSError(f"{path}: ffmpeg could not write the video: {e}") from None
    return path
