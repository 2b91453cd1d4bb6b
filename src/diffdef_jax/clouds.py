"""Validation of user-supplied point clouds: one place that names every problem clearly."""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np
from plyfile import PlyData, PlyElement, PlyElementParseError, PlyHeaderParseError

from diffdef_jax.atomic import write_bytes

MIN_POINTS = 16


def check_cloud(
    cloud, name: str = "cloud", *, batched: bool | None = None, min_points: int = MIN_POINTS
) -> np.ndarray:
    """Return ``cloud`` as float32 NumPy after checking it is a well-formed point cloud.

    Accepts ``(N, 3)`` or, when ``batched`` is not False, ``(B, N, 3)``. Raises ``ValueError``
    naming ``name`` and the problem: wrong type/dtype, wrong rank, last axis not 3, too few
    points, NaN or Inf.
    """
    try:
        arr = np.asarray(cloud)
    except Exception as e:  # ragged lists etc.
        raise ValueError(f"{name}: cannot be read as an array ({e})") from None
    if arr.dtype == object or not (
        np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)
    ):
        raise ValueError(f"{name}: expected a numeric array of points, got dtype {arr.dtype}")
    ranks = {2} if batched is False else ({3} if batched else {2, 3})
    if arr.ndim not in ranks:
        want = " or ".join({2: "(N, 3)", 3: "(B, N, 3)"}[r] for r in sorted(ranks))
        raise ValueError(f"{name}: expected shape {want}, got {arr.shape}")
    if arr.shape[-1] != 3:
        raise ValueError(f"{name}: last axis must hold x, y, z (size 3), got shape {arr.shape}")
    if arr.shape[-2] == 0:
        raise ValueError(f"{name}: the cloud is empty (shape {arr.shape})")
    if arr.shape[-2] < min_points:
        raise ValueError(
            f"{name}: needs at least {min_points} points, got {arr.shape[-2]} (shape {arr.shape})"
        )
    if arr.ndim == 3 and arr.shape[0] == 0:
        raise ValueError(f"{name}: the batch is empty (shape {arr.shape})")
    if not np.all(np.isfinite(arr)):
        bad = int(np.size(arr) - np.count_nonzero(np.isfinite(arr)))
        raise ValueError(f"{name}: contains {bad} NaN/Inf values")
    return arr.astype(np.float32, copy=False)


def load_cloud(source, name: str = "cloud", **kw) -> np.ndarray:
    """Load a cloud from an array, a ``.npy`` file or an ASCII / binary little-endian ``.ply``."""
    if isinstance(source, (str, os.PathLike)):
        path = Path(source)
        if not path.exists():
            raise ValueError(f"{name}: file not found: {path}")
        suffix = path.suffix.lower()
        if suffix == ".npy":
            try:
                source = np.load(path, allow_pickle=False)
            except Exception as e:
                raise ValueError(f"{name}: cannot read {path} as .npy ({e})") from None
        elif suffix == ".ply":
            source = read_ply(path)
        else:
            raise ValueError(f"{name}: unsupported file type {suffix!r} (use .npy or .ply)")
    return check_cloud(source, name, **kw)


def write_ply(path: str | os.PathLike, points: np.ndarray,
              colors: np.ndarray | None = None) -> None:
    """Write an ASCII PLY (``plyfile``; opens in Open3D and MeshLab); atomic."""
    pts = check_cloud(points, "points", batched=False, min_points=1)
    fields = [("x", "f4"), ("y", "f4"), ("z", "f4")]
    if colors is not None:
        colors = np.asarray(colors)
        if colors.shape != (len(pts), 3):
            raise ValueError(f"colors: expected shape ({len(pts)}, 3), got {colors.shape}")
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vertex = np.empty(len(pts), dtype=fields)
    for i, c in enumerate("xyz"):
        vertex[c] = pts[:, i]
    if colors is not None:
        rgb = np.clip(np.asarray(colors, np.float64), 0, 255).astype(np.uint8)
        for i, c in enumerate(("red", "green", "blue")):
            vertex[c] = rgb[:, i]
    buf = io.BytesIO()
    PlyData([PlyElement.describe(vertex, "vertex")], text=True).write(buf)
    write_bytes(path, buf.getvalue())


def read_ply(path: str | os.PathLike) -> np.ndarray:
    """The x, y, z vertex properties of a PLY file (ASCII or binary, ``plyfile``) as
    float32 ``(N, 3)``; ``ValueError`` for a file that is not a readable PLY, is truncated or
    lacks x/y/z."""
    path = Path(path)
    with open(path, "rb") as f:
        magic = f.read(3)
    if magic != b"ply":
        raise ValueError(f"{path}: not a PLY file (missing 'ply' magic)")
    try:
        ply = PlyData.read(str(path))
    except PlyHeaderParseError as e:
        raise ValueError(f"{path}: not a PLY file (bad header: {e})") from None
    except (PlyElementParseError, EOFError, ValueError, IndexError) as e:
        raise ValueError(f"{path}: truncated PLY ({e})") from None
    if "vertex" not in ply:
        raise ValueError(f"{path}: PLY has no vertex element")
    vert = ply["vertex"].data
    names = vert.dtype.names or ()
    if not {"x", "y", "z"} <= set(names):
        raise ValueError(f"{path}: PLY vertices lack x/y/z properties")
    return np.stack([np.asarray(vert[c], np.float64) for c in "xyz"], axis=1).astype(np.float32)
