"""Validation of user-supplied point clouds: one place that names every problem clearly."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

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
    """Write an ASCII PLY (opens in Open3D and MeshLab); atomic."""
    from diffdef_jax.atomic import write_text

    pts = check_cloud(points, "points", batched=False, min_points=1)
    header = ["ply", "format ascii 1.0", f"element vertex {len(pts)}",
              "property float x", "property float y", "property float z"]
    if colors is not None:
        colors = np.asarray(colors)
        if colors.shape != (len(pts), 3):
            raise ValueError(f"colors: expected shape ({len(pts)}, 3), got {colors.shape}")
        header += ["property uchar red", "property uchar green", "property uchar blue"]
    header.append("end_header")
    rows = []
    for i, p in enumerate(pts):
        row = f"{p[0]:.6f} {p[1]:.6f} {p[2]:.6f}"
        if colors is not None:
            c = np.clip(colors[i], 0, 255).astype(int)
            row += f" {c[0]} {c[1]} {c[2]}"
        rows.append(row)
    write_text(path, "\n".join(header + rows) + "\n")


def read_ply(path: str | os.PathLike) -> np.ndarray:
    """Read the x, y, z vertex properties of an ASCII or binary_little_endian PLY file."""
    path = Path(path)
    with open(path, "rb") as f:
        raw = f.read()
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise ValueError(f"{path}: not a PLY file (missing 'ply' magic or 'end_header')")
    header = raw[:end].decode("ascii", "replace").splitlines()
    body = raw[end + len(b"end_header"):].lstrip(b"\r").lstrip(b"\n")
    fmt, n, props, in_vertex = None, 0, [], False
    for line in header:
        tok = line.split()
        if not tok:
            continue
        if tok[0] == "format":
            fmt = tok[1]
        elif tok[0] == "element":
            in_vertex = tok[1] == "vertex"
            if in_vertex:
                n = int(tok[2])
        elif tok[0] == "property" and in_vertex:
            props.append((tok[-1], tok[1]))
    names = [p[0] for p in props]
    if not {"x", "y", "z"} <= set(names):
        raise ValueError(f"{path}: PLY vertices lack x/y/z properties")
    if fmt == "ascii":
        rows = body.decode("ascii").split("\n")[:n]
        data = np.array([[float(v) for v in r.split()[: len(names)]] for r in rows if r.strip()])
        if data.shape[0] != n:
            raise ValueError(f"{path}: truncated PLY (expected {n} vertices, got {data.shape[0]})")
    elif fmt == "binary_little_endian":
        types = {"float": "<f4", "float32": "<f4", "double": "<f8", "float64": "<f8",
                 "uchar": "u1", "uint8": "u1", "char": "i1", "int": "<i4", "int32": "<i4",
                 "uint": "<u4", "short": "<i2", "ushort": "<u2"}
        dt = np.dtype([(nm, types[t]) for nm, t in props])
        if len(body) < n * dt.itemsize:
            raise ValueError(f"{path}: truncated PLY (expected {n} vertices)")
        rec = np.frombuffer(body[: n * dt.itemsize], dtype=dt)
        data = np.stack([rec[c].astype(np.float64) for c in names], axis=1)
    else:
        raise ValueError(f"{path}: unsupported PLY format {fmt!r}")
    idx = [names.index(c) for c in "xyz"]
    return data[:, idx].astype(np.float32)
