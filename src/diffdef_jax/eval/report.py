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
  the ground-truth goals), ``num_plans`` (C,) int;
  optional ``mode_shares`` (C, K) (DiffDef: share of the samples nearest each mode) and
  ``sample_mode_values`` (C, S) (the mode value, e.g. yaw in rad, of each sample's nearest mode);
- ``meta.json``: task, model, success threshold, Chamfer convention;
- optional ``goal_examples.npz`` (current (E,N,3), context (E,M,3), predicted (E,S,N,3),
  predicted_mode (E,S), gt_goals (E,K,N,3)) for the goal figure;
- optional ``frames.npy`` ((T,H,W,3) uint8 rendered frames) or ``servo_particles.npy``
  ((T,P,3) particle positions) for the MP4 of one servo sequence.

``write_report`` writes ``summary.json``, ``summary.md``, ``violins.png``, ``goals.png`` (when
examples exist), ``modes.png`` (DiffDef), ``servo.mp4`` (when frames exist). ``write_sweep``
combines several experiments' summaries into a table and a plot. Every file is written atomically.
"""

from __future__ import annotations

import io
import json
import math
from collections.abc import Callable, Mapping
from pathlib import Path

import gin
import numpy as np

from diffdef_jax import atomic, video

SUCCESS_THRESHOLD = 0.99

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
    "least 99% of the object's points past the target plane (retraction) / inside the box "
    "footprint (packaging)",
    "median_task_pct": "median over those trials of the share (%) of points past the target "
    "plane (retraction: the paper's per-trial 'success') / inside the box (packaging: coverage)",
    "mean_task_pct": "mean of the same share (%)",
    "goal_chamfer_mean": "mean over trials of the minimum over the demonstrated modes of the "
    "Chamfer distance between the predicted goal and that mode's ground-truth goal cloud",
    "goal_chamfer_median": "median of the same",
    "final_chamfer_mean": "mean over trials of the minimum over modes of the Chamfer distance "
    "between the final (servoed) object cloud and the ground-truth goal clouds",
    "final_chamfer_median": "median of the same",
    "commitment_median": "median over trials (and DiffDef's samples) of where the predicted "
    "goal's centroid sits between the average of the demonstrated modes' centroids (0) and its "
    "nearest mode's centroid (1): a goal that averages the modes scores about 0, one that picks "
    "a mode about 1 (eval.metrics.mode_commitment; None where the modes share a centroid, as "
    "packaging's yaw modes do)",
    "mean_plans": "mean number of DeformerNet plans (re-planned actions) executed per trial",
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
    if task not in ("retraction", "packaging"):
        raise ValueError(f"unknown task {task!r}")
    unstable = np.asarray(res["unstable"], bool)
    ok = ~unstable
    out: dict = {"num_trials": int(len(unstable)), "num_unstable": int(unstable.sum())}
    closed = "task_fraction" in res
    out["closed_loop"] = bool(closed)
    if closed:
        frac = np.asarray(res["task_fraction"], np.float64)
        if task == "retraction":
            contact = np.asarray(res.get("tool_contact", np.zeros_like(unstable)), bool)
            free = ok & ~contact
            out["collision_avoidance_pct"] = (
                100.0 * float(free.sum()) / float(ok.sum()) if ok.any() else None
            )
            scored = free
        else:
            scored = ok
        out["num_scored"] = int(scored.sum())
        out["success_pct"] = (
            100.0 * float((frac[scored] >= SUCCESS_THRESHOLD).mean()) if scored.any() else None
        )
        out["median_task_pct"] = _stat(100.0 * frac[scored], np.median)
        out["mean_task_pct"] = _stat(100.0 * frac[scored], np.mean)
    keys = ("goal_chamfer", "final_chamfer") if closed else ("goal_chamfer",)
    for k in keys:
        if k in res:
            v = np.asarray(res[k], np.float64)[ok]
            out[f"{k}_mean"] = _stat(v, np.mean)
            out[f"{k}_median"] = _stat(v, np.median)
    if "sample_commitment" in res:
        out["commitment_median"] = _stat(np.asarray(res["sample_commitment"])[ok], np.median)
    if closed and "num_plans" in res:
        out["mean_plans"] = _stat(np.asarray(res["num_plans"])[ok], np.mean)
    if "mode_shares" in res:
        shares = np.asarray(res["mode_shares"], np.float64)[ok]
        if shares.size:
            out["mode_shares_mean"] = [float(s) for s in shares.mean(axis=0)]
            out["min_mode_share_mean"] = float(shares.min(axis=1).mean())
            out["all_modes_covered_pct"] = 100.0 * float((shares > 0).all(axis=1).mean())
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
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    atomic.write_bytes(path, buf.getvalue())


def _plt():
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
    if task == "retraction":
        contact = np.asarray(res.get("tool_contact", np.zeros_like(ok)), bool)
        scored, name = ok & ~contact, "past target plane (%)\ncollision-free trials"
    else:
        scored, name = ok, "inside box (%)"
    closed = "task_fraction" in res
    fig, axes = plt.subplots(1, 2, figsize=(8, 3.5))
    if closed:
        _violin(axes[0], [100 * np.asarray(res["task_fraction"])[scored]], [label], name, "%")
        cham = [np.asarray(res["goal_chamfer"])[ok], np.asarray(res["final_chamfer"])[ok]]
        labels = ["goal", "final shape"]
    else:
        axes[0].text(0.5, 0.5, "open loop: no controller,\nno task share", ha="center",
                     va="center", transform=axes[0].transAxes)
        axes[0].set_axis_off()
        cham, labels = [np.asarray(res["goal_chamfer"])[ok]], ["goal"]
    _violin(axes[1], cham, labels, "Chamfer to ground truth", "Chamfer (m²)")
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
            if model == "diffdef" and modes is not None:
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


def summary_markdown(summary: Mapping, meta: Mapping) -> str:
    """Markdown of the summary: a metric / value / definition table and the run's provenance."""
    lines = [f"# {meta.get('experiment', 'experiment')}: {summary['task']} with {summary['model']}",
             ""]
    for k in ("num_demos", "preset", "config_hash", "bindings", "command", "git_commit"):
        if k in meta and meta[k] not in (None, [], ""):
            lines.append(f"- {k}: `{meta[k]}`")
    lines += ["", "| metric | value | definition |", "|---|---|---|"]
    for k, v in summary.items():
        if k in ("task", "model"):
            continue
        lines.append(f"| {k} | {_fmt(v)} | {DEFINITIONS.get(k, '')} |")
    hist = summary.get("mode_value_histogram")
    if hist:
        lines += ["", "Mode-value histogram (bin start rad: count): "
                  + ", ".join(f"{e:.2f}: {c}" for e, c in zip(hist["edges"], hist["counts"],
                                                               strict=False))]
    lines += ["", CHAMFER_CONVENTION, ""]
    return "\n".join(lines)


@gin.configurable("report", module="diffdef_jax.eval.report",
                  denylist=["eval_dir", "out_dir", "meta", "log"])
def write_report(
    eval_dir: str | Path,
    out_dir: str | Path,
    meta: Mapping | None = None,
    log: Callable[[str], None] = print,
    mp4: bool = True,
    mp4_fps: int = 4,
) -> dict:
    """Write summary.json/md and the figures for one experiment; return the summary dict."""
    eval_dir, out_dir = Path(eval_dir), Path(out_dir)
    res, emeta = load_results(eval_dir)
    meta = {**emeta, **dict(meta or {})}
    task, model = meta.get("task"), meta.get("model", "diffdef")
    if task is None:
        raise ValueError(f"{eval_dir}/meta.json does not name the task")
    summary = summarize(res, task, model)
    files = ["summary.json", "summary.md", "violins.png"]
    label = f"{model} ({meta.get('num_demos', '?')} demos)"
    plot_violins(res, task, out_dir / "violins.png", label)
    ex_path = eval_dir / "goal_examples.npz"
    if ex_path.is_file():
        with np.load(ex_path, allow_pickle=False) as z:
            plot_goal_examples({k: z[k] for k in z.files}, model, out_dir / "goals.png")
        files.append("goals.png")
    if plot_modes(summary, out_dir / "modes.png"):
        files.append("modes.png")
    if mp4:
        frames = None
        if (eval_dir / "frames.npy").is_file():
            frames = np.load(eval_dir / "frames.npy", allow_pickle=False)
        elif (eval_dir / "servo_particles.npy").is_file():
            frames = frames_from_particles(np.load(eval_dir / "servo_particles.npy"))
        if frames is not None:
            video.write_mp4(out_dir / "servo.mp4", frames, fps=mp4_fps)
            files.append("servo.mp4")
    doc = {"meta": meta, "metrics": summary, "definitions": DEFINITIONS,
           "chamfer": CHAMFER_CONVENTION, "files": files}
    atomic.write_json(out_dir / "summary.json", doc)
    atomic.write_text(out_dir / "summary.md", summary_markdown(summary, meta))
    log(f"[report] {out_dir}: " + ", ".join(files))
    return {"files": files, "metrics": summary}


# ------------------------------------------------------------------ sweeps

SWEEP_METRICS = {
    "retraction": ("collision_avoidance_pct", "median_task_pct", "success_pct",
                   "goal_chamfer_median", "commitment_median"),
    "packaging": ("median_task_pct", "success_pct", "final_chamfer_median",
                  "goal_chamfer_median"),
}


def write_sweep(task: str, rows: Mapping[str, Mapping], out_dir: str | Path) -> dict:
    """Combine experiments' ``summary.json`` docs (name -> doc) into sweep.json/md/png."""
    if task not in SWEEP_METRICS:
        raise ValueError(f"unknown task {task!r}")
    if not rows:
        raise ValueError("sweep: no experiment summaries to combine")
    out_dir = Path(out_dir)
    metrics = SWEEP_METRICS[task]
    table = []
    for name, doc in rows.items():
        m, meta = doc["metrics"], doc.get("meta", {})
        table.append({"experiment": name, "model": m.get("model"),
                      "num_demos": meta.get("num_demos"), **{k: m.get(k) for k in metrics}})
    table.sort(key=lambda r: (r["model"] != "diffdef", r["num_demos"] or 0))
    md = [f"# {task} sweep", "", "| experiment | model | demos | " + " | ".join(metrics) + " |",
          "|---|---|---|" + "---|" * len(metrics)]
    for r in table:
        md.append(f"| {r['experiment']} | {r['model']} | {r['num_demos']} | "
                  + " | ".join(_fmt(r[k]) for k in metrics) + " |")
    md += ["", "Definitions:", ""] + [f"- {k}: {DEFINITIONS[k]}" for k in metrics] + [
        "", CHAMFER_CONVENTION, ""]
    plt = _plt()
    fig, axes = plt.subplots(1, len(metrics), figsize=(3.6 * len(metrics), 3.2))
    for ax, k in zip(np.atleast_1d(axes), metrics, strict=False):
        for model, style in (("diffdef", "o-"), ("defgoalnet", "s")):
            pts = [(r["num_demos"], r[k]) for r in table
                   if r["model"] == model and r[k] is not None and r["num_demos"]]
            if pts:
                x, y = zip(*sorted(pts), strict=False)
                ax.plot(x, y, style, label=model)
        ax.set_xscale("log")
        ax.set_xlabel("demos")
        ax.set_title(k, fontsize=9)
        ax.legend(fontsize=7)
    _save_fig(fig, out_dir / "sweep.png")
    atomic.write_json(out_dir / "sweep.json", {"task": task, "rows": table,
                                               "definitions": {k: DEFINITIONS[k] for k in metrics}})
    atomic.write_text(out_dir / "sweep.md", "\n".join(md))
    return {"rows": table, "files": ["sweep.json", "sweep.md", "sweep.png"]}
