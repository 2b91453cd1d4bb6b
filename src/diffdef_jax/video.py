"""The one MP4 writer of the codebase: H.264 through ``imageio`` + ``imageio-ffmpeg``, atomic.

Used by the report (``eval/report/videos.py``: ``servo.mp4``) and ``diffdef render``
(``rollout.mp4``).
"""

from __future__ import annotations

import os
import tempfile
import warnings
from pathlib import Path

import imageio.v2 as imageio
import numpy as np

from diffdef_jax import atomic


def check_frames(frames) -> np.ndarray:
    """``frames`` as contiguous ``(T, H, W, 3)`` uint8, padded (edge pixels repeated) to even
    ``H`` and ``W`` (yuv420p needs them); ``ValueError`` for anything else."""
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or len(frames) == 0 or 0 in frames.shape[1:3]:
        raise ValueError(f"frames: expected a non-empty (T, H, W, 3) array, got {frames.shape}")
    if frames.dtype != np.uint8:
        if not np.issubdtype(frames.dtype, np.number) or not np.all(np.isfinite(frames)):
            raise ValueError(f"frames: expected finite numeric pixels, got dtype {frames.dtype}")
        frames = np.clip(frames, 0, 255).astype(np.uint8)
    pad_h, pad_w = frames.shape[1] % 2, frames.shape[2] % 2
    if pad_h or pad_w:
        frames = np.pad(frames, ((0, 0), (0, pad_h), (0, pad_w), (0, 0)), mode="edge")
    return np.ascontiguousarray(frames)


def write_mp4(path: str | os.PathLike, frames, fps: float = 8, quality: float = 7) -> Path:
    """Encode ``(T, H, W, 3)`` frames as an H.264 MP4 (yuv420p, plays everywhere) at ``path``.

    Encoded into a temporary sibling, then moved into place atomically: a reader sees the old
    file or the new one, never a partial video. Returns ``path``.
    """
    if not fps > 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    frames = check_frames(frames)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".partial.mp4", dir=path.parent)
    os.close(fd)
    try:
        with warnings.catch_warnings():  # ffmpeg runs in a subprocess: JAX's fork warning is moot
            warnings.filterwarnings("ignore", message=".*fork.*", category=RuntimeWarning)
            with imageio.get_writer(tmp, format="FFMPEG", fps=fps, codec="libx264",
                                    quality=quality, pixelformat="yuv420p",
                                    macro_block_size=1) as w:
                for f in frames:
                    w.append_data(f)
        with open(tmp, "rb") as f:
            data = f.read()
    finally:
        Path(tmp).unlink(missing_ok=True)
    atomic.write_bytes(path, data)
    return path


def read_frames(path: str | os.PathLike) -> np.ndarray:
    """All frames of a video as ``(T, H, W, 3)`` uint8 (for tests and checks)."""
    with warnings.catch_warnings():  # ffmpeg runs in a subprocess: JAX's fork warning is moot
        warnings.filterwarnings("ignore", message=".*fork.*", category=RuntimeWarning)
        with imageio.get_reader(str(path), format="FFMPEG") as r:
            return np.stack([np.asarray(f) for f in r])
