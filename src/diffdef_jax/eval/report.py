"""The experiment report: metrics with their definitions, violin plots, goal figures, an MP4.

Input is the evaluation stage's directory (``runs/EXP/eval/``), which holds

- ``results.npz``: one entry per test trial (C trials):
  ``unstable`` (C,) bool (the simulation went unstable: excluded and counted),
  ``tool_contact`` (C,) bool (any object-tool contact while servoing; retraction),
  ``task_fraction`` (C,) float in [0, 1] (share of tissue points past the target plane /
  of pillow points inside the box after servoing),
  ``goal_chamfer`` (C,) float (min over the demonstrated modes of the Chamfer distance from the
  predicted goal to the ground-truth goals), ``goal_mode`` (C,) int (that argmin),
  ``final_chamfer`` (C,) float (min over modes of the Chamfer distance from the final shape to
  the ground-truth goals), ``final_goal_chamfer`` (C,) float (Chamfer distance from the final
  shape to the goal it servoed to), ``num_plans`` (C,) int, ``predicted_goal`` (C, N, 3) (the
  goal servoed to) and ``final_cloud`` (C, N, 3) (the object's cloud at the end, NaN-free);
  optional ``mode_shares`` (C, K) (DiffDef: share of the samples nearest each mode) and
  ``sample_mode_values`` (C, S) (the mode value, e.g. yaw in rad, of each sample's nearest mode);
- ``meta.json``: task, model, success threshold, Chamfer convention;
- optional ``goal_examples.npz`` (current (E,N,3), context (E,M,3), predicted (E,S,N,3),
  predicted_mode (E,S), gt_goals (E,K,N,3)) for the goal figure;
- optional ``frames.npy`` ((T,H,W,3) uint8 rendered frames of one servo sequence) or
  ``servo_particles.npy`` ((C,T+1,P,3) every trial's particle positions at the start of each
  plan and at the end; an older (T+1,P,3) file holds trial 0 only).

The controller's ceiling (the ``ceiling`` stage, ``eval.ceiling``) has the same layout per row:
``CEILING_DIR/demonstrated/`` and ``CEILING_DIR/demonstrated_average/`` each hold a
``results.npz`` (the closed-loop fields above, the servoed ``goal`` and its ``mode``) and a
``meta.json``.

``write_report`` writes ``summary.json``, ``summary.md`` (every rate and median with its 95 %
interval, ``eval/stats.py``; then the model's closed-loop metrics beside the ceiling's rows),
``trials.npz`` (the per-trial arrays, goal examples and context parameters: the folder stands
alone), ``trials_demonstrated.npz`` / ``trials_demonstrated_average.npz`` (the ceiling's rows),
``violins.png``, ``goals.png`` (when examples exist),
``modes.png`` (DiffDef), and the servo videos (``diffdef_jax.video``): from
``servo_particles.npy`` one ``servo_mode{k}.mp4`` per demonstrated mode k, the first stable
trial whose servoed goal is nearest mode k (``video_trials``), rendered by MuJoCo with that
trial's context and goal; ``servo.mp4`` from ``frames.npy`` or an older single-trial file.
``write_sweep`` combines several experiments into ``sweep.json`` / ``sweep.md`` (intervals,
p-values of each DiffDef row against DefGoalNet@1000, and the ceiling's rows ``demonstrated``
and ``demonstrated_average``, once per distinct ceiling) and the paper's figure set
(``violins_task.png``, ``violins_goal_chamfer.png``, ``collision_avoidance.png`` or
``success.png``, ``sweep.png``, ``goal_gallery.png``). Every file is written atomically.
"""

from __future__ import annotations

import io
import json
import math
from collections.abc import Callable, Mapping
from pathlib import Path

import gin
import jax
import numpy as np

from diffdef_jax import atomic, video
from diffdef_jax.data import store
from diffdef_jax.eval import stats
from diffdef_jax.eval.ceiling import ROW_DEFINITIONS as CEILING_DEFINITIONS
from diffdef_jax.eval.ceiling import ROWS as CEILING_ROWS
from diffdef_jax.models import registry
from diffdef_jax.sim import render, tasks

MM2 = 1e6  # m² -> mm² (the figures and tables state Chamfer distances in mm²)

#: A sample "commits" to a mode when its commitment (eval.metrics.mode_commitment) is at least
#: this (the bar for a clean goal: the "samples with commitment ≥ 0.7" rows of results/README.md).
COMMITTED = 0.7

DEFINITIONS = {
    "num_trials": "test contexts evaluated (one closed-loop trial each)",
    "closed_loop": "whether the predicted goals were servoed to in the simulator (False: "
    "no controller/servo was available, only goal quality is measured)",
    "num_scored": "trials the task share is scored over (retraction: collision-free and "
    "stable; packaging: stable)",
    "num_unstable": "trials whose simulation went unstable (NaN or exploding velocity); "
    "excluded from every other metric and counted here",
    "collision_avoidance_pct": "retraction: % of stable trials in which the tissue never "
    "touched the tool while servoing to the predicted goal",
    "success_pct": "% of trials (retraction: of the collision-free ones) that ended with at "
    "least 99% of the object's points past the target plane (retraction) / inside the box's "
    "walls and below its rim (packaging)",
    "median_task_pct": "median over those trials of the share (%) of points past the target "
    "plane (retraction: the paper's per-trial 'success') / inside the box (packaging: coverage)",
    "mean_task_pct": "mean of the same share (%)",
    "goal_chamfer_mean": "mean over trials of the minimum over the demonstrated modes of the "
    "Chamfer distance between the predicted goal and that mode's ground-truth goal cloud",
    "goal_chamfer_median": "median of the same",
    "final_chamfer_mean": "mean over trials of the minimum over modes of the Chamfer distance "
    "between the final (servoed) object cloud and the ground-truth goal clouds",
    "final_chamfer_median": "median of the same",
    "final_goal_chamfer_mean": "mean over trials of the Chamfer distance (m²) between the final "
    "(servoed) object cloud and the goal cloud it was servoed to: whether the controller reached "
    "the goal it was given",
    "final_goal_chamfer_median": "median of the same",
    "commitment_median": "median over trials (and DiffDef's samples) of where the predicted "
    "goal's centroid sits between the average of the demonstrated modes' centroids (0) and its "
    "nearest mode's centroid (1): a goal that averages the modes scores about 0, one that picks "
    "a mode about 1 (eval.metrics.mode_commitment; None where the modes share a centroid, as "
    "packaging's yaw modes do)",
    "committed_samples_pct": f"DiffDef: % of samples whose commitment is >= {COMMITTED} (a goal "
    "that picked a mode, not a blend of them)",
    "clean_all_modes_pct": "DiffDef: % of contexts in which every demonstrated mode is the "
    f"nearest mode of at least one sample with commitment >= {COMMITTED}",
    "mean_plans": "mean number of DeformerNet plans (re-planned actions) executed per trial",
    "goal_filter_passed_pct": "sample-and-filter (evaluation.goal_filter): % of contexts in "
    "which one of the drawn goals passed the task's geometric check (Task.goal_check: every "
    "point clear of the tool's cloud by the margin / inside the box its cloud outlines); the "
    "others servo the best-scoring draw",
    "goal_filter_draws_mean": "sample-and-filter: mean draws per context until one passed (the "
    "filter's cost in DiffDef samples; the whole budget where none passed)",
    "goal_check_servoed_median": "sample-and-filter: median over contexts of the servoed goal's "
    "check score (share of its points that pass)",
    "goal_check_first_draw_median": "sample-and-filter: the same for each context's first draw "
    "(what is servoed to without the filter)",
    "mode_shares_mean": "DiffDef: mean over contexts of the share of samples whose nearest "
    "ground-truth mode (by Chamfer) is mode k, per k",
    "min_mode_share_mean": "DiffDef: mean over contexts of the smallest per-mode share "
    "(1/K is perfect balance over K modes, 0 means some mode is never produced)",
    "all_modes_covered_pct": "DiffDef: % of contexts in which every mode got at least one sample",
    "mode_value_histogram": "DiffDef: histogram of the mode value (packaging: yaw, rad) of "
    "each sample's nearest ground-truth mode",
}
CHAMFER_CONVENTION = (
    "Chamfer distance = mean over a of min_b |a-b|^2 + mean over b of min_a |a-b|^2 "
    "(metres^2; diffdef_jax.eval.metrics.chamfer)"
)

REQUIRED = ("unstable", "goal_chamfer")


def load_results(eval_dir: str | Path) -> tuple[dict[str, np.ndarray], dict]:
    """Read ``results.npz`` and ``meta.json`` from ``eval_dir`` with clear errors."""
    eval_dir = Path(eval_dir)
    path = eval_dir / "results.npz"
    if not path.is_file():
        raise FileNotFoundError(f"no evaluation results at {path}")
    try:
        with np.load(path, allow_pickle=False) as z:
            res = {k: np.asarray(z[k]) for k in z.files}
    except Exception as e:  # zip/npy errors
        raise ValueError(f"{path}: cannot read evaluation results ({e})") from None
    missing = [k for k in REQUIRED if k not in res]
    if missing:
        raise ValueError(f"{path}: missing fields {missing}")
    n = len(res["unstable"])
    for k, v in res.items():
        if v.ndim == 0 or v.shape[0] != n:
            raise ValueError(f"{path}: field {k} has shape {v.shape}, expected leading axis {n}")
    meta_path = eval_dir / "meta.json"
    meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
    return res, meta


def _stat(x: np.ndarray, fn) -> float | None:
    x = np.asarray(x, dtype=np.float64)
    x = x[np.isfinite(x)]
    return float(fn(x)) if x.size else None


def summarize(res: Mapping[str, np.ndarray], task: str, model: str) -> dict:
    """Compute the summary metrics (see ``DEFINITIONS``) from per-trial results.

    Closed-loop metrics (collision avoidance, success, task share, final Chamfer, plans) are
    computed only when the results hold ``task_fraction`` (an open-loop evaluation, without a
    controller, measures goal quality only).
    """
    spec = tasks.get(task)
    unstable = np.asarray(res["unstable"], bool)
    ok = ~unstable
    out: dict = {"num_trials": int(len(unstable)), "num_unstable": int(unstable.sum())}
    closed = "task_fraction" in res
    out["closed_loop"] = bool(closed)
    if closed:
        frac = np.asarray(res["task_fraction"], np.float64)
        if spec.has_tool:
            contact = np.asarray(res.get("tool_contact", np.zeros_like(unstable)), bool)
            free = ok & ~contact
            out["collision_avoidance_pct"] = (
                100.0 * float(free.sum()) / float(ok.sum()) if ok.any() else None
            )
            if ok.any():
                out["collision_avoidance_ci95"] = stats.rate(free[ok])["ci95"]
            scored = free
        else:
            scored = ok
        out["num_scored"] = int(scored.sum())
        out["success_pct"] = (
            100.0 * float((frac[scored] >= spec.success_fraction).mean()) if scored.any()
            else None
        )
        if scored.any():
            out["success_ci95"] = stats.rate(frac[scored] >= spec.success_fraction)["ci95"]
        out["median_task_pct"] = _stat(100.0 * frac[scored], np.median)
        out["median_task_ci95"] = stats.median(100.0 * frac[scored])["ci95"]
        out["mean_task_pct"] = _stat(100.0 * frac[scored], np.mean)
    keys = (("goal_chamfer", "final_chamfer", "final_goal_chamfer") if closed
            else ("goal_chamfer",))
    for k in keys:
        if k in res:
            v = np.asarray(res[k], np.float64)[ok]
            out[f"{k}_mean"] = _stat(v, np.mean)
            out[f"{k}_median"] = _stat(v, np.median)
            out[f"{k}_median_ci95"] = stats.median(v)["ci95"]
    if "sample_commitment" in res:
        com = np.asarray(res["sample_commitment"], np.float64)[ok]
        out["commitment_median"] = _stat(com, np.median)
        out["commitment_median_ci95"] = stats.median(com)["ci95"]
        if np.isfinite(com).any():
            out["committed_samples_pct"] = 100.0 * float(np.mean(com[np.isfinite(com)]
                                                                 >= COMMITTED))
        if "sample_mode_values" in res and "mode_shares" in res and com.ndim == 2:
            vals = np.asarray(res["sample_mode_values"], np.float64)[ok]
            k = np.asarray(res["mode_shares"]).shape[1]
            clean = np.array([len(np.unique(v[c >= COMMITTED])) >= k
                              for v, c in zip(vals, com, strict=True)], bool)
            if clean.size:
                out["clean_all_modes_pct"] = 100.0 * float(clean.mean())
                out["clean_all_modes_ci95"] = stats.rate(clean)["ci95"]
    if closed and "num_plans" in res:
        out["mean_plans"] = _stat(np.asarray(res["num_plans"])[ok], np.mean)
    if "goal_draws" in res:  # evaluation.goal_filter: sample-and-filter
        passed = np.asarray(res["goal_passed"], bool)
        out["goal_filter_passed_pct"] = 100.0 * float(passed.mean())
        out["goal_filter_draws_mean"] = _stat(np.asarray(res["goal_draws"]), np.mean)
        scores = np.asarray(res["goal_check"], np.float64)
        picked = np.take_along_axis(scores, np.asarray(res["goal_pick"])[:, None], 1)[:, 0]
        out["goal_check_servoed_median"] = _stat(picked, np.median)
        out["goal_check_first_draw_median"] = _stat(scores[:, 0], np.median)
    if "mode_shares" in res:
        shares = np.asarray(res["mode_shares"], np.float64)[ok]
        if shares.size:
            out["mode_shares_mean"] = [float(s) for s in shares.mean(axis=0)]
            out["min_mode_share_mean"] = float(shares.min(axis=1).mean())
            out["all_modes_covered_pct"] = 100.0 * float((shares > 0).all(axis=1).mean())
            out["all_modes_covered_ci95"] = stats.rate((shares > 0).all(axis=1))["ci95"]
    if "sample_mode_values" in res:
        vals = np.asarray(res["sample_mode_values"], np.float64)[ok].ravel()
        vals = vals[np.isfinite(vals)]
        if vals.size:
            counts, edges = np.histogram(vals, bins=12, range=(-math.pi, math.pi))
            out["mode_value_histogram"] = {
                "edges": [float(e) for e in edges],
                "counts": [int(c) for c in counts],
            }
    out["task"] = task
    out["model"] = model
    return out


# ------------------------------------------------------------------ figures

def _save_fig(fig, path: Path) -> None:
    import matplotlib.pyplot as plt  # lazy, see _plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    atomic.write_bytes(path, buf.getvalue())


def _plt():
    # lazy: the Agg backend must be chosen before pyplot is first imported
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _violin(ax, data: list[np.ndarray], labels: list[str], title: str, ylabel: str):
    data = [np.asarray(d, np.float64)[np.isfinite(d)] for d in data]
    pos = [i for i, d in enumerate(data) if d.size]
    if pos:
        if all(np.ptp(data[i]) > 0 for i in pos):
            ax.violinplot([data[i] for i in pos], positions=pos, showmedians=True)
        else:  # a violin of a constant is empty: draw the points
            for i in pos:
                ax.scatter(np.full(data[i].shape, i), data[i], s=8)
    ax.set_xticks(range(len(labels)), labels)
    ax.set_title(title)
    ax.set_ylabel(ylabel)


def plot_violins(res: Mapping[str, np.ndarray], task: str, path: Path, label: str) -> None:
    """Violins of the task share (%) and of the goal / final Chamfer distances."""
    plt = _plt()
    ok = ~np.asarray(res["unstable"], bool)
    spec = tasks.get(task)
    if spec.has_tool:
        contact = np.asarray(res.get("tool_contact", np.zeros_like(ok)), bool)
        scored, name = ok & ~contact, f"{spec.fraction_label.capitalize()}\n(collision-free trials)"
    else:
        scored, name = ok, spec.fraction_label.capitalize()
    closed = "task_fraction" in res
    fig, axes = plt.subplots(1, 2, figsize=(8, 3.5))
    if closed:
        _violin(axes[0], [100 * np.asarray(res["task_fraction"])[scored]], [label], name,
                "points (%)")
        axes[0].set_ylim(-1, 101)
        cham = [MM2 * np.asarray(res["goal_chamfer"])[ok],
                MM2 * np.asarray(res["final_chamfer"])[ok]]
        labels = ["goal", "final shape"]
    else:
        axes[0].text(0.5, 0.5, "open loop: no controller,\nno task share", ha="center",
                     va="center", transform=axes[0].transAxes)
        axes[0].set_axis_off()
        cham, labels = [MM2 * np.asarray(res["goal_chamfer"])[ok]], ["goal"]
    _violin(axes[1], cham, labels, "Chamfer to the nearest demonstrated goal",
            "Chamfer distance (mm²)")
    axes[1].set_ylim(bottom=0)
    fig.suptitle(f"{label}: {task}")
    fig.tight_layout()
    _save_fig(fig, path)


def _scatter3(ax, pts, **kw):
    pts = np.asarray(pts)
    ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], s=kw.pop("s", 2), depthshade=False, **kw)


def plot_goal_examples(examples: Mapping[str, np.ndarray], model: str, path: Path) -> None:
    """One 3-D panel per context: context (grey), current (black), each ground-truth mode
    (faint, in its mode's colour), and the predicted goals: DiffDef samples coloured by their
    nearest mode, or DefGoalNet's single goal in red."""
    plt = _plt()
    cur, ctx, pred = examples["current"], examples["context"], examples["predicted"]
    modes = examples.get("predicted_mode")
    gt = examples.get("gt_goals")
    e = len(cur)
    fig = plt.figure(figsize=(4 * e, 4))
    colours = plt.get_cmap("tab10")
    for i in range(e):
        ax = fig.add_subplot(1, e, i + 1, projection="3d")
        _scatter3(ax, ctx[i], c="0.7", s=1, label="context")
        _scatter3(ax, cur[i], c="k", s=1, label="current")
        if gt is not None:
            for k in range(gt.shape[1]):
                _scatter3(ax, gt[i, k], color=colours(k % 10), s=1, alpha=0.15,
                          label=f"ground truth, mode {k}")
        p = pred[i] if pred[i].ndim == 3 else pred[i][None]
        for s in range(len(p)):
            if registry.get(model).generative and modes is not None:
                c = colours(int(modes[i, s]) % 10)
                lab = f"sample nearest mode {int(modes[i, s])}"
            else:
                c, lab = "tab:red", f"{model} goal"
            _scatter3(ax, p[s], color=c, s=2, label=lab)
        allp = np.concatenate([ctx[i], cur[i], p.reshape(-1, 3)])
        lo, hi = allp.min(0), allp.max(0)
        mid, r = (lo + hi) / 2, max(float((hi - lo).max()) / 2, 1e-3)
        ax.set_xlim(mid[0] - r, mid[0] + r)
        ax.set_ylim(mid[1] - r, mid[1] + r)
        ax.set_zlim(mid[2] - r, mid[2] + r)
        ax.set_title(f"context {i}")
        if i == 0:
            handles, labels = ax.get_legend_handles_labels()
            uniq = dict(zip(labels, handles, strict=False))
            ax.legend(uniq.values(), uniq.keys(), fontsize=6, loc="upper left", markerscale=4)
    _save_fig(fig, path)


def plot_modes(summary: Mapping, path: Path) -> bool:
    """Bar chart of the mean per-mode sample share and, when present, the mode-value histogram."""
    if "mode_shares_mean" not in summary:
        return False
    plt = _plt()
    hist = summary.get("mode_value_histogram")
    fig, axes = plt.subplots(1, 2 if hist else 1, figsize=(8 if hist else 4, 3.2), squeeze=False)
    shares = summary["mode_shares_mean"]
    axes[0, 0].bar(range(len(shares)), shares)
    axes[0, 0].set_xlabel("mode")
    axes[0, 0].set_ylabel("mean share of samples")
    axes[0, 0].set_ylim(0, 1)
    if hist:
        edges = np.asarray(hist["edges"])
        axes[0, 1].bar(edges[:-1], hist["counts"], width=np.diff(edges), align="edge")
        axes[0, 1].set_xlabel("mode value of nearest mode (rad)")
        axes[0, 1].set_ylabel("samples")
    _save_fig(fig, path)
    return True


def frames_from_particles(particles: np.ndarray, size: int = 240) -> np.ndarray:
    """Render a (T,P,3) particle trajectory as (T,size,size,3) uint8 scatter frames."""
    plt = _plt()
    particles = np.asarray(particles, np.float64)
    if particles.ndim != 3 or particles.shape[-1] != 3 or len(particles) == 0:
        raise ValueError(f"servo particles: expected (T, P, 3), got {particles.shape}")
    lo, hi = particles.reshape(-1, 3).min(0), particles.reshape(-1, 3).max(0)
    mid, r = (lo + hi) / 2, max(float((hi - lo).max()) / 2, 1e-3)
    frames = []
    for t in range(len(particles)):
        fig = plt.figure(figsize=(size / 80, size / 80), dpi=80)
        ax = fig.add_subplot(projection="3d")
        _scatter3(ax, particles[t], c="tab:blue", s=3)
        ax.set_xlim(mid[0] - r, mid[0] + r)
        ax.set_ylim(mid[1] - r, mid[1] + r)
        ax.set_zlim(mid[2] - r, mid[2] + r)
        ax.set_title(f"step {t}", fontsize=8)
        fig.canvas.draw()
        img = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
        plt.close(fig)
        frames.append(img)
    h = min(f.shape[0] for f in frames)
    w = min(f.shape[1] for f in frames)
    return np.stack([f[:h, :w] for f in frames]).astype(np.uint8)


# ------------------------------------------------------------------ the report

def _fmt(v) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, list):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    if isinstance(v, dict):
        return "(histogram)"
    return str(v)


#: summary key -> the key of its 95 % interval (same units as the value)
INTERVALS = {
    "collision_avoidance_pct": "collision_avoidance_ci95",
    "success_pct": "success_ci95",
    "median_task_pct": "median_task_ci95",
    "goal_chamfer_median": "goal_chamfer_median_ci95",
    "final_chamfer_median": "final_chamfer_median_ci95",
    "final_goal_chamfer_median": "final_goal_chamfer_median_ci95",
    "commitment_median": "commitment_median_ci95",
    "all_modes_covered_pct": "all_modes_covered_ci95",
    "clean_all_modes_pct": "clean_all_modes_ci95",
}
INTERVAL_NOTE = (
    "95 % intervals: Wilson score intervals for rates (%), percentile bootstrap over trials "
    f"({stats.BOOTSTRAP_SAMPLES} resamples, numpy seed {stats.BOOTSTRAP_SEED}) for medians "
    "(diffdef_jax.eval.stats)."
)


def _fmt_ci(ci) -> str:
    if ci is None:
        return ""
    return f"[{ci[0]:.4g}, {ci[1]:.4g}]"


#: The closed-loop metrics the report sets beside the ceiling's rows (those a row has).
CEILING_METRICS = ("num_trials", "num_unstable", "num_scored", "collision_avoidance_pct",
                   "success_pct", "median_task_pct", "mean_task_pct", "goal_chamfer_median",
                   "final_chamfer_median", "final_goal_chamfer_median", "mean_plans")


def ceiling_markdown(summary: Mapping, ceiling: Mapping[str, Mapping]) -> list[str]:
    """Lines of the table that sets the model's closed-loop metrics beside the ceiling's rows
    (``ceiling``: row -> its summary), value [95 % interval] per cell, with the rows'
    definitions."""
    rows = [(f"{summary.get('model')} (its own goals)", summary)] + list(ceiling.items())
    keys = [k for k in CEILING_METRICS if any(k in m for _, m in rows)]
    if not keys:
        return []

    def cell(m, k):
        ci = _fmt_ci(m.get(INTERVALS[k])) if k in INTERVALS else ""
        return _fmt(m.get(k)) + (f" {ci}" if ci else "")

    lines = ["## The controller's ceiling", "",
             "The same controller and contexts servoed to the demonstrated goals (Chamfer in "
             "m²):", "", "| goals servoed to | " + " | ".join(keys) + " |",
             "|---|" + "---|" * len(keys)]
    for name, m in rows:
        lines.append(f"| {name} | " + " | ".join(cell(m, k) for k in keys) + " |")
    lines += [""] + [f"- {r}: {CEILING_DEFINITIONS[r]}" for r in ceiling] + [""]
    return lines


def summary_markdown(summary: Mapping, meta: Mapping,
                     ceiling: Mapping[str, Mapping] | None = None) -> str:
    """Markdown of the summary: a metric / value / 95 % interval / definition table, the model
    beside the ceiling's rows (``ceiling``: row -> its summary), and the run's provenance."""
    lines = [f"# {meta.get('experiment', 'experiment')}: {summary['task']} with {summary['model']}",
             ""]
    for k in ("num_demos", "split", "latent_prior", "preset", "config_hash", "bindings",
              "command", "git_commit"):
        if k in meta and meta[k] not in (None, [], ""):
            lines.append(f"- {k}: `{meta[k]}`")
    ci_keys = set(INTERVALS.values())
    lines += ["", "| metric | value | 95 % interval | definition |", "|---|---|---|---|"]
    for k, v in summary.items():
        if k in ("task", "model") or k in ci_keys:
            continue
        ci = _fmt_ci(summary.get(INTERVALS[k])) if k in INTERVALS else ""
        lines.append(f"| {k} | {_fmt(v)} | {ci} | {DEFINITIONS.get(k, '')} |")
    hist = summary.get("mode_value_histogram")
    if hist:
        lines += ["", "Mode-value histogram (bin start rad: count): "
                  + ", ".join(f"{e:.2f}: {c}" for e, c in zip(hist["edges"], hist["counts"],
                                                               strict=False))]
    lines += [""] + (ceiling_markdown(summary, ceiling) if ceiling else [])
    lines += [INTERVAL_NOTE, "", CHAMFER_CONVENTION, ""]
    return "\n".join(lines)


def headline(summary: Mapping, ceiling: Mapping[str, Mapping] | None = None) -> str:
    """A few lines for the terminal: the task metrics with their 95 % intervals, then the
    ceiling's rows (``ceiling``: row -> its summary) on the closed-loop ones."""
    rows = []
    for k, label in (("collision_avoidance_pct", "collision avoidance %"),
                     ("success_pct", "success %"),
                     ("median_task_pct", f"median % {tasks.get(summary['task']).fraction_label}"),
                     ("goal_chamfer_median", "goal Chamfer median (mm²)"),
                     ("final_chamfer_median", "final Chamfer median (mm²)"),
                     ("final_goal_chamfer_median", "final-to-goal Chamfer median (mm²)")):
        v = summary.get(k)
        if v is None and k not in summary:
            continue
        ci = summary.get(INTERVALS[k])
        scale = MM2 if "chamfer" in k else 1.0
        rows.append((label, stats.fmt_interval(
            None if v is None else v * scale,
            None if ci is None else [c * scale for c in ci])))
    width = max((len(lab) for lab, _ in rows), default=0)
    rows = [f"  {lab:<{width}}  {val}" for lab, val in rows]
    n = f"{summary.get('num_trials')} trials, {summary.get('num_unstable')} unstable"
    out = [f"{summary.get('model')} on {summary.get('task')} ({n}); value [95 % interval]:"]
    out += rows
    for row, m in (ceiling or {}).items():
        if not m.get("closed_loop"):
            continue
        cells = []
        for k, label, scale in (("collision_avoidance_pct", "collision avoidance %", 1.0),
                                ("success_pct", "success %", 1.0),
                                ("final_goal_chamfer_median", "final-to-goal Chamfer mm²", MM2)):
            if k in m:
                v = m[k]
                cells.append(f"{label} {'n/a' if v is None else f'{v * scale:.3g}'}")
        out.append(f"  ceiling, servoed to the {row.replace('_', ' ')} goals: "
                   + ", ".join(cells))
    return "\n".join(out)


def print_headline(report_dir: str | Path, log: Callable[[str], None] = print) -> None:
    """Print the headline table of ``report_dir/summary.json`` and where the report is."""
    report_dir = Path(report_dir)
    path = report_dir / "summary.json"
    if not path.is_file():
        log(f"no report at {report_dir} (the report stage did not run)")
        return
    doc = json.loads(path.read_text())
    log(headline(doc["metrics"], (doc.get("ceiling") or {}).get("rows")))
    log(f"report: {report_dir / 'summary.md'}")
    figs = [f for f in doc.get("files", []) if f.endswith((".png", ".mp4"))]
    if figs:
        log("figures: " + ", ".join(str(report_dir / f) for f in figs))


@gin.configurable("report", module="diffdef_jax.eval.report",
                  denylist=["eval_dir", "out_dir", "meta", "log", "test_dir", "ceiling_dir"])
def write_report(
    eval_dir: str | Path,
    out_dir: str | Path,
    meta: Mapping | None = None,
    log: Callable[[str], None] = print,
    mp4: bool = True,
    mp4_fps: int = 4,
    test_dir: str | Path | None = None,
    mujoco_video: bool = True,
    ceiling_dir: str | Path | None = None,
) -> dict:
    """Write summary.json/md, ``trials.npz`` and the figures for one experiment; return the
    summary dict. ``test_dir``: the test set the evaluation used (its context parameters go
    into ``trials.npz``). ``ceiling_dir``: the ceiling stage's directory; each of its rows
    present is summarised beside the model (``summary.json``'s ``ceiling``) and its per-trial
    arrays written to ``trials_<row>.npz``."""
    eval_dir, out_dir = Path(eval_dir), Path(out_dir)
    res, emeta = load_results(eval_dir)
    meta = {**emeta, **dict(meta or {})}
    task, model = meta.get("task"), meta.get("model", "diffdef")
    if task is None:
        raise ValueError(f"{eval_dir}/meta.json does not name the task")
    summary = summarize(res, task, model)
    write_trials(out_dir / "trials.npz", eval_dir, res, meta, test_dir)
    files = ["summary.json", "summary.md", "trials.npz", "violins.png"]
    ceiling, ceiling_files = {}, {}
    for row in CEILING_ROWS if ceiling_dir is not None else ():
        row_dir = Path(ceiling_dir) / row
        if not (row_dir / "results.npz").is_file():
            continue
        cres, cmeta = load_results(row_dir)
        ceiling[row] = summarize(cres, task, row)
        ceiling_files[row] = f"trials_{row}.npz"
        write_trials(out_dir / ceiling_files[row], row_dir, cres, {**meta, **cmeta, "model": row},
                     test_dir)
        files.append(ceiling_files[row])
    label = f"{model} ({meta.get('num_demos', '?')} demos)"
    plot_violins(res, task, out_dir / "violins.png", label)
    ex_path = eval_dir / "goal_examples.npz"
    if ex_path.is_file():
        with np.load(ex_path, allow_pickle=False) as z:
            plot_goal_examples({k: z[k] for k in z.files}, model, out_dir / "goals.png")
        files.append("goals.png")
    if plot_modes(summary, out_dir / "modes.png"):
        files.append("modes.png")
    videos: list[dict] = []
    if mp4:
        if (eval_dir / "frames.npy").is_file():
            frames = np.load(eval_dir / "frames.npy", allow_pickle=False)
            video.write_mp4(out_dir / "servo.mp4", frames, fps=mp4_fps)
            videos.append({"file": "servo.mp4", "trial": 0})
        elif (eval_dir / "servo_particles.npy").is_file():
            parts = np.load(eval_dir / "servo_particles.npy", allow_pickle=False)
            videos = write_servo_videos(task, parts, res, out_dir, fps=mp4_fps,
                                        mujoco_video=mujoco_video, log=log)
        files += [v["file"] for v in videos]
    doc = {"meta": meta, "metrics": summary, "definitions": DEFINITIONS,
           "chamfer": CHAMFER_CONVENTION, "files": files, "videos": videos}
    if ceiling:
        doc["ceiling"] = {"rows": ceiling, "files": ceiling_files,
                          "definitions": {r: CEILING_DEFINITIONS[r] for r in ceiling},
                          "dir": str(ceiling_dir), "key": meta.get("ceiling_key")}
    atomic.write_json(out_dir / "summary.json", doc)
    atomic.write_text(out_dir / "summary.md", summary_markdown(summary, meta, ceiling))
    log(f"[report] {out_dir}: " + ", ".join(files))
    return {"files": files, "metrics": summary, "ceiling": ceiling}


def video_trials(res: Mapping[str, np.ndarray], num_trials: int) -> list[tuple[int, int | None]]:
    """``(trial, mode)`` of the servo videos among the first ``num_trials`` trials: for each
    demonstrated mode, in mode order, the first stable trial whose servoed goal is nearest that
    mode (``goal_mode``); ``[(0, None)]`` when the results name no modes."""
    if "goal_mode" not in res:
        return [(0, None)]
    mode = np.asarray(res["goal_mode"])[:num_trials]
    stable = ~np.asarray(res.get("unstable", np.zeros(len(mode), bool)), bool)[:num_trials]
    out = []
    for k in np.unique(mode):
        hit = np.flatnonzero((mode == k) & stable)
        if len(hit):
            out.append((int(hit[0]), int(k)))
    return out or [(0, None)]


def write_servo_videos(task: str, particles: np.ndarray, res: Mapping[str, np.ndarray],
                       out_dir: Path, fps: int = 4, mujoco_video: bool = True,
                       log: Callable[[str], None] = print) -> list[dict]:
    """One MP4 per demonstrated mode (``video_trials``) from the recorded servo states
    ``particles`` ((C, T+1, P, 3); (T+1, P, 3) is trial 0 alone, written as ``servo.mp4``).
    Each shows the trial's states up to its last plan, rendered by MuJoCo with the trial's
    context (``trials.npz``'s parameters) and servoed goal (``predicted_goal``) overlaid, or as
    scatter frames where MuJoCo cannot render. Returns ``{file, trial, context_id, mode,
    num_plans, renderer}`` per video."""
    particles = np.asarray(particles)
    single = particles.ndim == 3
    if single:
        particles = particles[None]
    if particles.ndim != 4 or particles.shape[-1] != 3:
        raise ValueError(f"servo particles: expected (C, T, P, 3), got {particles.shape}")
    trials, _, _ = load_trials(out_dir / "trials.npz")
    picks = [(0, None)] if single else video_trials(res, len(particles))
    out = []
    for i, k in picks:
        name = "servo.mp4" if k is None or single else f"servo_mode{k}.mp4"
        plans = np.asarray(res.get("num_plans", ()))
        n = int(plans[i]) + 1 if len(plans) > i and not single else particles.shape[1]
        traj = particles[i, : max(1, min(n, particles.shape[1]))]
        frames, how = None, "scatter"
        if mujoco_video:
            try:
                frames, how = _mujoco_servo_frames(task, traj, trials, i), "mujoco"
            except Exception as e:  # no GL, a scene that does not match, ...
                log(f"[report] {name}: MuJoCo rendering unavailable ({e}); scatter frames "
                    "instead")
        if frames is None:
            frames = frames_from_particles(traj)
        video.write_mp4(out_dir / name, frames, fps=fps)
        cid = trials.get("context_id")
        v = {"file": name, "trial": int(i), "mode": k, "num_plans": int(len(traj) - 1),
             "context_id": None if cid is None else int(np.asarray(cid)[i]), "renderer": how}
        log(f"[report] {name}: trial {i} (mode {k}, {v['num_plans']} plans) rendered by "
            + ("MuJoCo (skinned lattice, goal cloud in green)" if how == "mujoco"
               else "matplotlib"))
        out.append(v)
    return out


def _mujoco_servo_frames(task: str, particles: np.ndarray, trials: Mapping[str, np.ndarray],
                         i: int) -> np.ndarray:
    """Trial ``i``'s recorded servo states rendered by MuJoCo, with its context (the test
    set's parameters in ``trials.npz``) and its servoed goal overlaid."""
    if "context_params" not in trials:
        raise ValueError("trials.npz has no context parameters (report without the test set)")
    batch = tasks.get(task).context_from_vector(np.asarray(trials["context_params"])[i:i + 1])
    ctx = jax.tree.map(lambda x: x[0], batch)
    goal = trials.get("predicted_goal")
    goal = None if goal is None else np.asarray(goal)[i]
    return render.servo_frames(task, particles, ctx, goal)


# ------------------------------------------------------------------ per-trial arrays

EXAMPLE_FIELDS = ("current", "context", "predicted", "predicted_mode", "gt_goals")


def write_trials(path: Path, eval_dir: Path, res: Mapping[str, np.ndarray], meta: Mapping,
                 test_dir: str | Path | None = None) -> None:
    """``trials.npz``: everything the report and a sweep recompute their numbers and figures
    from, so a report folder stands alone.

    - every per-trial array of ``results.npz`` (leading axis C: ``unstable``, ``tool_contact``,
      ``task_fraction``, ``goal_chamfer``, ``final_chamfer``, ``context_id``, ...,
      ``predicted_goal`` and ``final_cloud``);
    - ``context_params`` (C, D) and ``context_param_names`` (D,) from the test set when
      ``test_dir`` is given;
    - ``example_{current,context,predicted,predicted_mode,gt_goals}`` and
      ``example_context_id`` (E,): the goal examples (predicted goals of the first E trials);
    - ``meta_json``: the report's meta as a JSON string.
    """
    arrays = {k: np.asarray(v) for k, v in res.items()}
    if test_dir is not None and "context_id" in arrays:
        test, manifest = store.read_dataset(test_dir, verify=False,
                                            fields=["context_id", "context_params"])
        where = {int(c): i for i, c in enumerate(np.asarray(test["context_id"]))}
        idx = [where.get(int(c), -1) for c in arrays["context_id"]]
        if min(idx, default=0) >= 0:
            arrays["context_params"] = np.asarray(test["context_params"])[idx]
            names = (getattr(manifest, "meta", None) or {}).get("context_param_names")
            if names:
                arrays["context_param_names"] = np.asarray([str(n) for n in names])
    ex_path = Path(eval_dir) / "goal_examples.npz"
    if ex_path.is_file():
        with np.load(ex_path, allow_pickle=False) as z:
            for k in z.files:
                arrays[f"example_{k}"] = np.asarray(z[k])
        e = len(arrays.get("example_current", ()))
        if "context_id" in arrays:
            arrays["example_context_id"] = arrays["context_id"][:e]
    arrays["meta_json"] = np.asarray(json.dumps(dict(meta), sort_keys=True, default=str))
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic.write_bytes(path, buf.getvalue())


def load_trials(path: str | Path) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], dict]:
    """``(per_trial, examples, meta)`` from a ``trials.npz`` (see :func:`write_trials`)."""
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: np.asarray(z[k]) for k in z.files}
    meta = json.loads(str(arrays.pop("meta_json"))) if "meta_json" in arrays else {}
    examples = {k[len("example_"):]: arrays.pop(k) for k in list(arrays)
                if k.startswith("example_")}
    return arrays, examples, meta


def trial_values(trials: Mapping[str, np.ndarray], task: str) -> dict[str, np.ndarray]:
    """The per-trial quantities a sweep compares (same selection as :func:`summarize`):
    ``collision_free`` (stable trials, retraction), ``success`` and ``task_pct`` (scored
    trials), ``goal_chamfer_mm2`` / ``final_chamfer_mm2`` / ``final_goal_chamfer_mm2`` (stable
    trials, mm²),
    ``commitment`` (stable trials and samples)."""
    ok = ~np.asarray(trials["unstable"], bool)
    out: dict[str, np.ndarray] = {}
    if "task_fraction" in trials:
        frac = np.asarray(trials["task_fraction"], np.float64)
        scored = ok
        spec = tasks.get(task)
        if spec.has_tool:
            contact = np.asarray(trials.get("tool_contact", np.zeros_like(ok)), bool)
            out["collision_free"] = ~contact[ok]
            scored = ok & ~contact
        out["success"] = frac[scored] >= spec.success_fraction
        out["task_pct"] = 100.0 * frac[scored]
    for k in ("goal_chamfer", "final_chamfer", "final_goal_chamfer"):
        if k in trials and (k == "goal_chamfer" or "task_fraction" in trials):
            out[f"{k}_mm2"] = MM2 * np.asarray(trials[k], np.float64)[ok]
    if "sample_commitment" in trials:
        out["commitment"] = np.asarray(trials["sample_commitment"], np.float64)[ok].ravel()
    return out


# ------------------------------------------------------------------ sweeps

#: column -> (heading, kind, per-trial array of :func:`trial_values`, summary key, scale);
#: kind "rate" (Wilson interval, Fisher's exact test) or "median" (bootstrap, Mann-Whitney U)
SWEEP_COLUMNS = {
    "collision_avoidance": ("collision avoidance (%)", "rate", "collision_free",
                            "collision_avoidance_pct", 1.0),
    "task_share": ("median task share (%, scored trials)", "median", "task_pct",
                   "median_task_pct", 1.0),
    "success": ("success (%, ≥ 99 % of points)", "rate", "success", "success_pct", 1.0),
    "goal_chamfer": ("goal Chamfer, median (mm²)", "median", "goal_chamfer_mm2",
                     "goal_chamfer_median", MM2),
    "final_chamfer": ("final-shape Chamfer, median (mm²)", "median", "final_chamfer_mm2",
                      "final_chamfer_median", MM2),
    "final_goal_chamfer": ("final shape to its goal, Chamfer median (mm²)", "median",
                           "final_goal_chamfer_mm2", "final_goal_chamfer_median", MM2),
    "commitment": ("mode commitment, median", "median", "commitment", "commitment_median", 1.0),
}


def sweep_columns(task) -> tuple[str, ...]:
    """The columns of ``task``'s sweep table (collision and commitment where there is a tool to
    avoid between two retraction directions)."""
    if tasks.get(task).has_tool:
        return ("collision_avoidance", "task_share", "success", "goal_chamfer", "final_chamfer",
                "final_goal_chamfer", "commitment")
    return ("task_share", "success", "final_chamfer", "final_goal_chamfer", "goal_chamfer")


COLUMN_DEFINITIONS = {
    "collision_avoidance": DEFINITIONS["collision_avoidance_pct"],
    "task_share": "median over the scored trials (stable, and collision-free where there is a "
    "tool) of the % of the object the task scores after servoing (retraction: points past the "
    "target plane; packaging: points inside the box, the coverage)",
    "success": DEFINITIONS["success_pct"],
    "goal_chamfer": "median over stable trials of the Chamfer distance (mm²) between the "
    "servoed predicted goal and the nearest demonstrated mode's goal",
    "final_chamfer": "median over stable trials of the Chamfer distance (mm²) between the final "
    "shape and the nearest demonstrated mode's goal",
    "final_goal_chamfer": "median over stable trials of the Chamfer distance (mm²) between the "
    "final shape and the goal it was servoed to (the model's goal; the ceiling rows: the "
    "demonstrated goal or the demonstrated average)",
    "commitment": DEFINITIONS["commitment_median"],
}
NO_TEST = {"commitment"}  # per-sample values, not independent trials: interval only
#: The columns an open-loop run (``evaluation.closed_loop = False``) has: the goals' quality.
OPEN_LOOP_COLUMNS = ("goal_chamfer", "commitment")


def sweep_metrics(task) -> tuple[str, ...]:
    """The summaries' own keys, kept flat in sweep.json's rows."""
    return tuple(SWEEP_COLUMNS[c][3] for c in sweep_columns(task))


#: How the sweep's tables and figures name the ceiling's rows.
CEILING_LABELS = {"demonstrated": "demonstrated goal",
                  "demonstrated_average": "demonstrated average"}


def is_ceiling(row: Mapping) -> bool:
    """Whether a sweep row is one of the controller's ceiling rows (``eval.ceiling.ROWS``)."""
    return row.get("model") in CEILING_ROWS


def _generative(row: Mapping) -> bool:
    return not is_ceiling(row) and registry.get(row.get("model")).generative

SWEEP_NOTE = (
    "Cells: value [95 % interval]; p: two-sided test against the DefGoalNet@1000 row "
    "(Fisher's exact test for rates, Mann-Whitney U for per-trial values), computed from each "
    "report's trials.npz. " + INTERVAL_NOTE + " Percentages over the trials each metric is "
    "defined on (see the definitions); Chamfer in mm² (squared distances, 1 m² = 1e6 mm²). "
    "The controller's ceiling (rows demonstrated and demonstrated_average, not tested): the "
    "same controller and contexts servoed to the demonstrated goals, one mode per context "
    "drawn from its key, and to the camera cloud of the particle-wise average of the modes' "
    "goal states: the demonstrated row is what a perfect goal model gets through this controller."
)


def paper_order(row: Mapping) -> tuple:
    """DefGoalNet first, then DiffDef, each by decreasing number of demonstrations (the paper's
    DefGoalNet@1000, DiffDef@1000, @100, @10), then the ceiling's rows."""
    if is_ceiling(row):
        return (2, CEILING_ROWS.index(row["model"]), str(row.get("experiment")))
    return (int(_generative(row)), -(row.get("num_demos") or 0),
            str(row.get("experiment")))


def model_label(row: Mapping, sep: str = "@") -> str:
    """How tables and figures name a sweep row: the ceiling row's label, a variant's bindings
    (``param = value``, a ``--vary`` sweep), else the model and its demonstrations."""
    if is_ceiling(row):
        return CEILING_LABELS[row["model"]].replace(" ", "\n" if sep == "\n" else " ")
    if row.get("variant"):
        return ("\n" if sep == "\n" else ", ").join(
            f"{k.rsplit('.', 1)[-1]} = {v}" for k, v in row["variant"].items())
    name = registry.get(row.get("model")).label
    return f"{name}{sep}{row.get('num_demos')}" if row.get("num_demos") else name


def _baseline(table: list[dict]) -> dict | None:
    dgn = [r for r in table if not _generative(r) and not is_ceiling(r)]
    if not dgn:
        return None
    exact = [r for r in dgn if r["num_demos"] == 1000]
    return exact[0] if exact else max(dgn, key=lambda r: r["num_demos"] or 0)


def _column_stats(col: str, values: Mapping[str, np.ndarray] | None, summary: Mapping) -> dict:
    _, kind, arr, skey, scale = SWEEP_COLUMNS[col]
    if values is not None and arr in values:
        x = values[arr]
        if kind == "rate":
            r = stats.rate(x)
            return {"value": r["pct"], "ci95": r["ci95"], "k": r["k"], "n": r["n"]}
        m = stats.median(x)
        return {"value": m["median"], "ci95": m["ci95"], "n": m["n"]}
    v = summary.get(skey)  # no per-trial arrays: the summary's value (and interval, if any)
    ci = summary.get(INTERVALS.get(skey, ""), None)
    return {"value": None if v is None else v * scale,
            "ci95": None if ci is None else [c * scale for c in ci], "n": None}


def _p_value(col: str, a: Mapping[str, np.ndarray] | None,
             b: Mapping[str, np.ndarray] | None) -> tuple[float | None, str | None]:
    _, kind, arr, _, _ = SWEEP_COLUMNS[col]
    if col in NO_TEST or a is None or b is None or arr not in a or arr not in b:
        return None, None
    if kind == "rate":
        x, y = np.asarray(a[arr], bool), np.asarray(b[arr], bool)
        return stats.fisher_p(x.sum(), x.size, y.sum(), y.size), "fisher_exact"
    return stats.mann_whitney_p(a[arr], b[arr]), "mann_whitney_u"


def _cell(c: Mapping, digits: int = 3) -> str:
    out = stats.fmt_interval(c.get("value"), c.get("ci95"), digits)
    if c.get("test"):
        out += "; " + _p_text(c.get("p_vs_baseline"))
    return out


def _varied(variants: Mapping[str, Mapping[str, str]]) -> list[str]:
    """The selectors a sweep varies, in the order they first appear."""
    return list(dict.fromkeys(k for v in variants.values() for k in v))


def _p_text(p) -> str:
    t = stats.fmt_p(p)
    return f"p {t[0]} {t[1:]}" if t.startswith("<") else f"p = {t}"


def write_sweep(task: str, rows: Mapping[str, Mapping], out_dir: str | Path,
                report_dirs: Mapping[str, str | Path] | None = None,
                variants: Mapping[str, Mapping[str, str]] | None = None) -> dict:
    """Combine experiments' ``summary.json`` docs (name -> doc) into ``sweep.json``,
    ``sweep.md`` and the figure set.

    ``report_dirs`` (name -> the experiment's report folder) gives each experiment's
    ``trials.npz``: with it every rate and median gets its 95 % interval, each DiffDef row a
    p-value against DefGoalNet@1000, and the figures their per-trial violins and the goal
    gallery. Without it (or for a report without ``trials.npz``) the table shows the summary's
    values and the figures what those allow.

    The ceiling's rows (``"model": "demonstrated"`` and ``"demonstrated_average"``, from each
    summary's ``ceiling`` section and the report's ``trials_<row>.npz``) follow the models, once
    per distinct ceiling (its stage key): named by the row alone where every experiment shares
    one, else ``ROW (EXPERIMENT)`` after the first experiment that uses it; ``ceiling_of`` lists
    the experiments it serves.

    ``variants`` (name -> its varied bindings ``{selector: value}``: a sweep over bindings,
    ``experiment.sweep.run_vary_sweep``): each such row carries its ``variant``, the table gets
    a ``varied`` column and keeps the rows in the given order (the ceiling's rows after them),
    and the figures name the rows by their values. Where no row servoed its goals (every
    summary's ``closed_loop`` False: open-loop, goal-quality-only runs) the table has the goal
    columns only.
    """
    spec = tasks.get(task)
    if not rows:
        raise ValueError("sweep: no experiment summaries to combine")
    out_dir = Path(out_dir)
    cols = sweep_columns(spec)
    if all(doc["metrics"].get("closed_loop") is False for doc in rows.values()):
        cols = tuple(c for c in cols if c in OPEN_LOOP_COLUMNS)
    variants = dict(variants or {})
    given = {n: i for i, n in enumerate(rows)}
    table, values, examples = [], {}, {}

    def add(name: str, m: Mapping, num_demos, tpath: Path | None, extra=None) -> None:
        row = {"experiment": name, "model": m.get("model"), "num_demos": num_demos,
               "num_trials": m.get("num_trials"),
               **{k: m.get(k) for k in sweep_metrics(spec)}, **(extra or {})}
        if tpath is not None and tpath.is_file():
            trials, ex, _ = load_trials(tpath)
            values[name] = trial_values(trials, task)
            if ex:
                examples[name] = ex
        row["stats"] = {c: _column_stats(c, values.get(name), m) for c in cols}
        row["trials_npz"] = str(tpath) if name in values else None
        table.append(row)

    ceilings: dict[str, dict] = {}  # stage key -> the first summary's section and its users
    for name, doc in rows.items():
        m, meta = doc["metrics"], doc.get("meta", {})
        rdir = Path(report_dirs[name]) if report_dirs and name in report_dirs else None
        add(name, m, meta.get("num_demos"), None if rdir is None else rdir / "trials.npz",
            {"variant": dict(variants[name])} if name in variants else None)
        cl = doc.get("ceiling") or {}
        if cl.get("rows"):
            c = ceilings.setdefault(str(cl.get("key") or name),
                                    {"doc": cl, "dir": rdir, "experiments": []})
            c["experiments"].append(name)
    for key, c in ceilings.items():
        for row, m in c["doc"]["rows"].items():
            f = (c["doc"].get("files") or {}).get(row)
            add(row if len(ceilings) == 1 else f"{row} ({c['experiments'][0]})",
                {**m, "model": row}, None,
                None if c["dir"] is None or f is None else c["dir"] / f,
                {"ceiling_key": key, "ceiling_of": c["experiments"]})
    if variants:  # the sweep's own order, then the ceiling's rows
        table.sort(key=lambda r: (1,) + paper_order(r) if is_ceiling(r)
                   else (0, given.get(r["experiment"], len(given))))
    else:
        table.sort(key=paper_order)
    base = _baseline(table)
    for r in table:
        for c in cols:
            cell = r["stats"][c]
            cell["p_vs_baseline"], cell["test"] = (None, None)
            if base is not None and r is not base and _generative(r):
                cell["p_vs_baseline"], cell["test"] = _p_value(
                    c, values.get(r["experiment"]), values.get(base["experiment"]))
    heads = [SWEEP_COLUMNS[c][0] for c in cols]
    vcol = bool(variants)
    md = [f"# {task} sweep" + (" over " + ", ".join(_varied(variants)) if vcol else ""), "",
          "| experiment | " + ("varied | " if vcol else "") + "model | demos | trials | "
          + " | ".join(heads) + " |", "|---|" + ("---|" if vcol else "") + "---|---|---|"
          + "---|" * len(cols)]
    for r in table:
        cells = [_cell(r["stats"][c]) for c in cols]
        if r is base:
            cells = [x + " (baseline)" if x != "n/a" else x for x in cells]
        varied = ("; ".join(f"{k} = {v}" for k, v in (r.get("variant") or {}).items()) or "-"
                  if vcol else None)
        md.append(f"| {r['experiment']} | " + (f"{varied} | " if vcol else "")
                  + f"{model_label({**r, 'num_demos': None, 'variant': None})} | "
                  f"{_fmt(r['num_demos'])} | {_fmt(r['num_trials'])} | " + " | ".join(cells)
                  + " |")
    md += ["", SWEEP_NOTE, "", "Definitions:", ""] + [
        f"- {SWEEP_COLUMNS[c][0]}: {COLUMN_DEFINITIONS[c]}" for c in cols] + [
        f"- {r['experiment']}: {CEILING_DEFINITIONS[r['model']]} (the ceiling of "
        f"{', '.join(r['ceiling_of'])})" for r in table if is_ceiling(r)] + [
        "", CHAMFER_CONVENTION, ""]
    files = ["sweep.json", "sweep.md"]
    files += plot_sweep_figures(task, table, values, examples, out_dir,
                                title=(f"{task.capitalize()}: " + ", ".join(_varied(variants))
                                       if vcol else None))
    atomic.write_json(out_dir / "sweep.json", {
        "task": task, "rows": table,
        "order": ("the sweep's variants in the order given (the product of the --vary values, "
                  "the last varying fastest); then the ceiling's rows" if vcol else
                  "paper: DefGoalNet@1000, DiffDef@1000, @100, @10; then the ceiling's rows"),
        "varied": _varied(variants) if vcol else None,
        "baseline": None if base is None else base["experiment"],
        "columns": {c: SWEEP_COLUMNS[c][0] for c in cols}, "note": SWEEP_NOTE,
        "definitions": {k: DEFINITIONS[k] for k in sweep_metrics(spec)},
        "ceiling_definitions": dict(CEILING_DEFINITIONS),
        "column_definitions": {c: COLUMN_DEFINITIONS[c] for c in cols}, "files": files})
    atomic.write_text(out_dir / "sweep.md", "\n".join(md))
    return {"rows": table, "files": files}


# ------------------------------------------------------------------ the sweep's figures

def _colour(row: Mapping):
    plt = _plt()
    if is_ceiling(row):
        return "tab:green" if row["model"] == CEILING_ROWS[0] else "yellowgreen"
    if not _generative(row):
        return "tab:orange"
    n = row.get("num_demos") or 1
    shade = 0.45 + 0.45 * min(1.0, math.log10(max(n, 1)) / 3.0)  # more demos: darker blue
    return plt.get_cmap("Blues")(shade)


def _model_axis(ax, table: list[dict]) -> None:
    """One tick per sweep row, labelled by model and number of demonstrations."""
    ax.set_xticks(range(len(table)), [model_label(r, "\n") + " demos"
                                      if r.get("num_demos") and not r.get("variant")
                                      else model_label(r, "\n" if r.get("variant") else "@")
                                      for r in table])
    ax.set_xlim(-0.6, len(table) - 0.4)


def _violins(ax, table: list[dict], values: Mapping, arr: str, ylabel: str, title: str,
             percent: bool, col: str | None = None) -> bool:
    """One violin (with its points, median and bootstrap interval) per row that has ``arr``;
    with ``col``, each tested row's Mann-Whitney p-value against the baseline above it."""
    rng = np.random.default_rng(0)  # jitter only
    drawn = False
    for i, r in enumerate(table):
        x = values.get(r["experiment"], {}).get(arr)
        if x is None:
            continue
        x = np.asarray(x, np.float64)
        x = x[np.isfinite(x)]
        if x.size == 0:
            ax.text(i, 0.5, "no trials", ha="center", va="center", fontsize=8,
                    transform=ax.get_xaxis_transform())
            continue
        drawn = True
        if x.size > 1 and np.ptp(x) > 0:
            parts = ax.violinplot([x], positions=[i], widths=0.8, showextrema=False)
            for b in parts["bodies"]:
                b.set_facecolor(_colour(r))
                b.set_edgecolor("0.3")
                b.set_alpha(0.6)
        ax.scatter(i + rng.uniform(-0.12, 0.12, x.size), x, s=6, color="0.15", alpha=0.5,
                   zorder=3, linewidths=0)
        med, ci = float(np.median(x)), stats.bootstrap_median(x)
        ax.errorbar([i], [med], yerr=[[med - ci[0]], [ci[1] - med]], fmt="_", color="k",
                    markersize=22, capsize=6, lw=1.5, zorder=4)
        cell = r.get("stats", {}).get(col or "", {})
        if cell.get("test"):
            ax.text(i, 1.0, _p_text(cell.get("p_vs_baseline")), ha="center", va="bottom",
                    fontsize=8, transform=ax.get_xaxis_transform())
    _model_axis(ax, table)
    ax.set_ylabel(ylabel)
    tested = col is not None and any(r.get("stats", {}).get(col, {}).get("test") for r in table)
    ax.set_title(title + ("\np: Mann-Whitney U test vs DefGoalNet@1000" if tested else ""),
                 fontsize=10, pad=14 if tested else 6)
    if percent:
        ax.set_ylim(-1, 101)
        ax.set_yticks(range(0, 101, 20))
    else:
        ax.set_ylim(bottom=0)
    ax.grid(axis="y", alpha=0.3)
    return drawn


def _rate_bars(ax, table: list[dict], col: str, title: str) -> bool:
    drawn = False
    for i, r in enumerate(table):
        c = r["stats"].get(col, {})
        v = c.get("value")
        if v is None:
            continue
        drawn = True
        ax.bar(i, v, color=_colour(r), edgecolor="0.3", width=0.7)
        if c.get("ci95") is not None:
            lo, hi = c["ci95"]
            ax.errorbar([i], [v], yerr=[[v - lo], [hi - v]], fmt="none", color="k", capsize=6,
                        lw=1.5)
        lab = f"{v:.0f} %" + (f"\nn = {c['n']}" if c.get("n") else "")
        if v > 25:
            ax.text(i, 3, lab, ha="center", va="bottom", fontsize=8, color="white")
        else:
            top = c["ci95"][1] if c.get("ci95") is not None else v
            ax.text(i + 0.08, top + 2, lab, ha="left", va="bottom", fontsize=8)
        if c.get("test"):
            ax.text(i, 1.0, _p_text(c.get("p_vs_baseline")), ha="center", va="bottom",
                    fontsize=8, transform=ax.get_xaxis_transform())
    _model_axis(ax, table)
    ax.set_ylim(0, 100)
    ax.set_yticks(range(0, 101, 20))
    ax.set_ylabel("%")
    tested = any(r["stats"].get(col, {}).get("test") for r in table)
    ax.set_title(title + ("\np: Fisher's exact test vs DefGoalNet@1000" if tested else ""),
                 fontsize=10, pad=14 if tested else 6)
    ax.grid(axis="y", alpha=0.3)
    return drawn


def plot_sweep_figures(task: str, table: list[dict], values: Mapping, examples: Mapping,
                       out_dir: Path, title: str | None = None) -> list[str]:
    """The paper's figure set for a sweep; returns the files written.

    - ``violins_task.png``: per-trial task metric (retraction: % of tissue points past the
      target plane on collision-free trials; packaging: coverage %), one violin per
      model / dataset size in the paper's order, 0-100 axis;
    - ``violins_goal_chamfer.png``: the predicted goal's min-over-modes Chamfer (mm²);
    - ``collision_avoidance.png`` (retraction) / ``success.png`` (packaging): bars with 95 %
      Wilson intervals and the p-value against DefGoalNet@1000;
    - ``sweep.png``: the three panels side by side;
    - ``goal_gallery.png`` (when the reports hold goal examples).

    ``title``: the start of ``sweep.png``'s title (default: the models by their demos).
    """
    plt = _plt()
    spec = tasks.get(task)
    line = f"{100 * spec.success_fraction:.0f} %"
    task_title = (f"{spec.fraction_label.capitalize()}"
                  + (" (collision-free trials)" if spec.has_tool else ""))
    task_label = f"{spec.fraction_label} (%)"
    bar_col, bar_title = (("collision_avoidance", "Collision avoidance (95 % Wilson interval)")
                          if spec.has_tool else
                          ("success", f"Success: ≥ {line} {spec.fraction_label} "
                                      "(95 % Wilson interval)"))
    panels = [
        ("violins_task.png", lambda ax: _violins(ax, table, values, "task_pct", task_label,
                                                  task_title, True, "task_share")),
        ("violins_goal_chamfer.png", lambda ax: _violins(
            ax, table, values, "goal_chamfer_mm2", "Chamfer distance (mm²)",
            "Predicted goal vs nearest demonstrated mode (Chamfer)", False, "goal_chamfer")),
        (f"{bar_col}.png",
         lambda ax: _rate_bars(ax, table, bar_col, bar_title)),
    ]
    n = len(table)
    files = []
    for name, draw in panels:
        fig, ax = plt.subplots(figsize=(1.5 + 1.3 * n, 3.8))
        if draw(ax):
            fig.tight_layout()
            _save_fig(fig, out_dir / name)
            files.append(name)
        else:
            plt.close(fig)
    fig, axes = plt.subplots(1, 3, figsize=(3 * (1.5 + 1.3 * n), 3.8))
    for ax, (_, draw) in zip(axes, [panels[2], panels[0], panels[1]], strict=True):
        if not draw(ax):
            ax.text(0.5, 0.5, "no per-trial data", ha="center", va="center",
                    transform=ax.transAxes)
    fig.suptitle((title or f"{task.capitalize()}: DefGoalNet vs DiffDef by number of "
                  "demonstrations")
                 + ("; green: the controller servoed to the demonstrated goals (its ceiling)"
                    if any(is_ceiling(r) for r in table) else "")
                 + ". Black: rate with 95 % Wilson interval (bars), median with 95 % bootstrap "
                 "interval (violins); dots: trials", fontsize=10)
    fig.tight_layout()
    _save_fig(fig, out_dir / "sweep.png")
    files.append("sweep.png")
    if examples and plot_goal_gallery(task, table, examples, out_dir / "goal_gallery.png"):
        files.append("goal_gallery.png")
    return files


def plot_goal_gallery(task: str, table: list[dict], examples: Mapping[str, Mapping],
                      path: Path, max_contexts: int = 3, max_samples: int = 6) -> bool:
    """Qualitative figure: for a few test contexts (rows), the current cloud with the context,
    the demonstrated goals (one colour per mode), then each experiment's predicted goals in
    the paper's order (DiffDef: several samples, coloured by their nearest mode; DefGoalNet:
    its one goal, coloured by its nearest mode)."""
    plt = _plt()
    order = [r for r in table if r["experiment"] in examples]
    if not order:
        return False
    ref = next((examples[r["experiment"]] for r in order if _generative(r)),
               examples[order[0]["experiment"]])
    ids = list(np.asarray(ref.get("context_id", np.arange(len(ref["current"])))))[:max_contexts]
    if not ids:
        return False
    colours = plt.get_cmap("tab10")
    mode_col = lambda k: colours([0, 3, 2, 4, 5, 6, 8, 9][int(k) % 8])  # blue, red, green...
    ncol = 2 + len(order)
    fig = plt.figure(figsize=(2.6 * ncol, 2.7 * len(ids) + 0.6))

    def find(ex, cid):
        got = np.asarray(ex.get("context_id", np.arange(len(ex["current"]))))
        hit = np.flatnonzero(got == cid)
        return int(hit[0]) if hit.size else None

    handles = {}
    for row, cid in enumerate(ids):
        i = find(ref, cid)
        cur, ctx, gt = ref["current"][i], ref["context"][i], ref["gt_goals"][i]
        allp = np.concatenate([cur, ctx, gt.reshape(-1, 3)])
        lo, hi = allp.min(0), allp.max(0)
        mid, rad = (lo + hi) / 2, max(float((hi - lo).max()) / 2, 1e-3) * 1.05

        def panel(col, title, ctx=ctx, row=row, mid=mid, rad=rad):
            ax = fig.add_subplot(len(ids), ncol, row * ncol + col + 1, projection="3d")
            s = ax.scatter(ctx[:, 0], ctx[:, 1], ctx[:, 2], s=3, c="0.6", alpha=0.5,
                           depthshade=False)
            handles.setdefault(f"context ({tasks.get(task).context_label})", s)
            for k, lim in enumerate((ax.set_xlim, ax.set_ylim, ax.set_zlim)):
                lim(mid[k] - rad, mid[k] + rad)
            ax.view_init(elev=25, azim=-60)
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_zticks([])
            if row == 0:
                ax.set_title(title, fontsize=9)
            return ax

        ax = panel(0, "current shape + context")
        handles.setdefault("current shape", ax.scatter(*cur.T, s=4, c="k", depthshade=False))
        ax.text2D(-0.05, 0.5, f"test context {int(cid)}", transform=ax.transAxes,
                  rotation=90, va="center", fontsize=8)
        ax = panel(1, "demonstrated goals")
        for k in range(len(gt)):
            handles.setdefault(f"mode {k}", ax.scatter(*gt[k].T, s=4, color=mode_col(k),
                                                       depthshade=False))
        for c, r in enumerate(order):
            ex = examples[r["experiment"]]
            j = find(ex, cid)
            title = model_label(r) + (" samples" if _generative(r) else " goal")
            ax = panel(2 + c, title)
            if j is None:
                ax.text2D(0.5, 0.5, "not in examples", transform=ax.transAxes, ha="center")
                continue
            pred = np.asarray(ex["predicted"][j])
            pred = pred if pred.ndim == 3 else pred[None]
            modes = np.asarray(ex.get("predicted_mode", np.zeros((len(ex["predicted"]),
                                                                  len(pred)), int))[j])
            for s in range(min(len(pred), max_samples)):
                ax.scatter(*pred[s].T, s=3, color=mode_col(modes[s]), alpha=0.55,
                           depthshade=False)
    fig.legend(list(handles.values()), list(handles.keys()), loc="lower center",
               ncol=len(handles), fontsize=8, markerscale=3, frameon=False)
    fig.suptitle(f"{task.capitalize()}: predicted goals on test contexts (colour = nearest "
                 f"demonstrated mode; up to {max_samples} DiffDef samples each)", fontsize=10)
    fig.tight_layout(rect=(0, 0.05, 1, 0.97))
    _save_fig(fig, path)
    return True
