"""Matplotlib plots of point clouds (3-D scatter, equal aspect), written atomically as PNG.

No pyplot state: each plot builds its own ``matplotlib.figure.Figure`` on the Agg canvas, so it
is safe in headless runs and threads. Files go through ``diffdef_jax.atomic``.
"""

from __future__ import annotations

import io
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from diffdef_jax.atomic import write_bytes
from diffdef_jax.clouds import check_cloud

_COLORS = ["tab:red", "tab:blue", "tab:green", "tab:orange", "tab:purple", "tab:brown",
           "tab:pink", "tab:gray", "tab:olive", "tab:cyan"]


def _check_plane(plane):
    """``(point (3,), normal (3,))`` -> two float64 arrays; ValueError if malformed."""
    if not (isinstance(plane, Sequence) and len(plane) == 2):
        raise ValueError(f"plane: expected (point, normal), got {plane!r}")
    point, normal = (np.asarray(v, dtype=np.float64) for v in plane)
    if point.shape != (3,) or normal.shape != (3,):
        raise ValueError(f"plane: point and normal must be 3-vectors, got {point.shape}, "
                         f"{normal.shape}")
    if not (np.all(np.isfinite(point)) and np.all(np.isfinite(normal))):
        raise ValueError("plane: contains NaN/Inf")
    nn = np.linalg.norm(normal)
    if nn < 1e-12:
        raise ValueError("plane: normal is zero")
    return point, normal / nn


def _plane_patch(point, normal, half: float) -> np.ndarray:
    """Corners ``(4, 3)`` of a square of half side ``half`` in the plane, centred at ``point``."""
    helper = np.array([1.0, 0, 0]) if abs(normal[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(normal, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    return np.array([point + half * (a * e1 + b * e2)
                     for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))])


def cloud_figure(clouds: Mapping[str, np.ndarray], plane=None, title: str | None = None, *,
                 elev: float = 25.0, azim: float = -60.0, point_size: float = 3.0,
                 figsize: tuple[float, float] = (5.0, 5.0)):
    """A ``matplotlib.figure.Figure`` with one 3-D scatter per labelled cloud (equal aspect).

    ``plane``: optional ``(point, normal)`` drawn as a translucent square spanning the clouds.
    """
    # lazy: matplotlib is imported only by the commands that draw (diffdef render, reports)
    from matplotlib.figure import Figure
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    if not isinstance(clouds, Mapping) or len(clouds) == 0:
        raise ValueError("clouds: expected a non-empty mapping label -> (N, 3) points")
    arrs = {str(k): check_cloud(v, f"clouds[{k!r}]", batched=False, min_points=1)
            for k, v in clouds.items()}
    allpts = np.concatenate(list(arrs.values()), 0).astype(np.float64)
    lo, hi = allpts.min(0), allpts.max(0)
    center = (lo + hi) / 2
    half = max(float((hi - lo).max()) / 2, 1e-6) * 1.05

    fig = Figure(figsize=figsize)
    ax = fig.add_subplot(projection="3d")
    for i, (label, pts) in enumerate(arrs.items()):
        ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], s=point_size, c=_COLORS[i % len(_COLORS)],
                   label=f"{label} ({len(pts)})", depthshade=False)
    if plane is not None:
        point, normal = _check_plane(plane)
        # project the clouds' centre onto the plane so the patch sits where the data is
        foot = center - np.dot(center - point, normal) * normal
        ax.add_collection3d(Poly3DCollection([_plane_patch(foot, normal, half)],
                                             alpha=0.2, facecolor="tab:gray",
                                             edgecolor="k", label="target plane"))
    for setlim, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), center, strict=True):
        setlim(c - half, c + half)
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_zlabel("z")
    ax.view_init(elev=elev, azim=azim)
    ax.legend(loc="upper left", fontsize=7, markerscale=3)
    if title:
        ax.set_title(title, fontsize=9)
    return fig


def figure_png(fig, dpi: int = 100) -> bytes:
    """Render a Figure to PNG bytes (Agg canvas)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # lazy, as above

    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()


def plot_clouds(path: str | os.PathLike, clouds: Mapping[str, np.ndarray], plane=None,
                title: str | None = None, *, dpi: int = 100, **kw) -> Path:
    """Write a PNG 3-D scatter of labelled ``clouds`` (equal aspect) to ``path``, atomically.

    ``plane``: optional ``(point (3,), normal (3,))`` (e.g. the retraction target plane).
    Extra keywords go to ``cloud_figure`` (elev, azim, point_size, figsize). Returns the path.
    """
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ValueError(f"plot_clouds: path must end in .png, got {path}")
    write_bytes(path, figure_png(cloud_figure(clouds, plane, title, **kw), dpi=dpi))
    return path
