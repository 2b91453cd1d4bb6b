"""The servo videos: one MP4 per demonstrated mode from the recorded servo states.

``video_trials`` picks, per mode, the first stable trial whose servoed goal is nearest it;
``write_servo_videos`` renders each with MuJoCo (the trial's context and servoed goal) or,
where MuJoCo cannot render, as matplotlib scatter frames (``frames_from_particles``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path

import jax
import numpy as np

from diffdef_jax import video
from diffdef_jax.eval.report.figures import _plt, _scatter3
from diffdef_jax.eval.report.trials import load_trials
from diffdef_jax.sim import render, tasks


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
