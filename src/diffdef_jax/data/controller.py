"""Random-action controller (DeformerNet) data: random reachable states -> random gripper motions.

Recipe (the original DeformerNet's, ``docs/design.md``, scaled to our simulator):

1. reset a batch of environments to random task contexts (``sample_context``);
2. with probability ``pre_action_prob`` apply a random *first action* (per-task ranges, e.g. the
   tissue is pulled back / sideways / up) so that the motions start from varied reachable states;
3. draw ``motions`` random end-effector displacements ``a`` in turn (a walk) per environment: a
   translation uniform in ``±translation_frac · object extent`` per axis and a rotation about a
   uniform random axis by an angle uniform in ``[0, max_rotation_deg]``; bimanual scenes move
   both grippers as one rigid pair (a common rotation about their midpoint plus the common
   translation) plus a small independent translation per gripper
   (``bimanual_independent_frac`` of the range);
4. execute each ``a`` as ``substeps`` equal sub-actions (the same rotation axis, so they compose
   exactly), then ``settle_actions`` zero actions;
5. record pairs (current, goal): the goal is the partial-view cloud at the end of a motion, the
   current one of the states before it: the start of the motion and its sub-action ends (the
   original recipe: ``substeps`` pairs per motion), and with ``hindsight`` also every earlier
   state of the walk (its rest start, the first action's end, earlier motions and their
   sub-actions). The action of a pair is the transform between its two gripper poses, the env's
   ``(G, 6)`` action (world-frame translation (m) + rotation vector (rad) about each gripper's
   own position: ``relabel_action``): executed from the current state it moves the grippers
   exactly to the goal's poses. The gripper positions of the current state are the
   manipulation points. Hindsight pairs span several motions, so they hold the large
   displacements (a fold from rest) that a servo asks for in its first plans.
6. with ``goal_after_release`` (tasks whose servo lets go at the end, ``Task.release_at_end``:
   packaging) the goal of a pair is observed after releasing the motion's end state and
   settling (``Simulator.release``), while the walk goes on from the held state: the controller
   learns which held motion leaves the released object at the goal, which is what the servo's
   final cloud is scored on. Off by default: on packaging the released goal hides the motion's
   height, and the controller trained on it shrinks its steps and leaves the pillow on the box
   wall (0 % success against 57 %: ``bench/results/controller_budget_packaging.md``).

Motions whose state went unstable are dropped and redrawn. The clouds come from the task camera
of the demonstrations (``sim.observe``; the tool / box occludes the object), the observer
:mod:`diffdef_jax.eval.servo` also uses, so training and servoing see the same observations.
Output: a dataset of kind ``"controller"`` (``data.store``), written atomically and reused when
the configuration is unchanged (``build_controller_dataset``).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from pathlib import Path

import gin
import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from diffdef_jax.data import store
from diffdef_jax.geometry import manipulation_mask, quat_mul, quat_to_rotvec, rotvec_to_matrix
from diffdef_jax.sim import tasks
from diffdef_jax.sim.backends import Simulator
from diffdef_jax.sim.observe import ObsConfig, observe_batch, task_camera
from diffdef_jax.sim.scene import Scene, pose_vectors

BACKENDS = ("c", "mjx")
#: Clouds enter DeformerNet centred on the current cloud's mean and scaled by this factor
#: (1 unit = 2 cm); see ``controller_frame``. Training and the servo both apply it.
CLOUD_SCALE = 50.0



# ---------------------------------------------------------------------------------------------
# random motions


@gin.configurable(module="diffdef_jax.data.controller")
@dataclasses.dataclass(frozen=True)
class ControllerDataConfig:
    """Random-motion settings (see the module docstring). Fractions are of the object extent
    (the largest side of the rest lattice's bounding box)."""

    translation_frac: float = 0.3
    max_rotation_deg: float = 60.0
    pre_action_prob: float = 0.75
    pre_translation_range: tuple | None = None  # ((lo, hi),) * 3; None: the task's range
    pre_max_rotation_deg: float = 15.0
    substeps: int = 3
    settle_actions: int = 1
    motions: int = 1
    hindsight: bool = False
    goal_after_release: bool = False
    bimanual_independent_frac: float = 0.25
    batch_size: int = 32
    obs: ObsConfig | None = None  # None: ObsConfig() (gin-configurable)

    @property
    def observation(self) -> ObsConfig:
        return (self.obs or ObsConfig()).validate()

    def validate(self) -> None:
        for name in ("translation_frac", "max_rotation_deg", "pre_max_rotation_deg",
                     "bimanual_independent_frac"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"ControllerDataConfig.{name} must be finite and >= 0, got {v}")
        if not 0.0 <= self.pre_action_prob <= 1.0:
            raise ValueError(f"pre_action_prob must be in [0, 1], got {self.pre_action_prob}")
        if self.substeps < 1 or self.settle_actions < 0 or self.batch_size < 1:
            raise ValueError("need substeps >= 1, settle_actions >= 0 and batch_size >= 1")
        if not isinstance(self.motions, (int, np.integer)) or not 1 <= self.motions <= 16:
            raise ValueError(f"ControllerDataConfig.motions must be an int in [1, 16], got "
                             f"{self.motions!r}")
        if self.pre_translation_range is not None:
            r = np.asarray(self.pre_translation_range, float)
            if r.shape != (3, 2) or not np.all(r[:, 0] <= r[:, 1]):
                raise ValueError("pre_translation_range must be ((lo, hi),) * 3 with lo <= hi, "
                                 f"got {self.pre_translation_range}")

    @property
    def records_per_walk(self) -> int:
        """Pairs one walk (first action + ``motions`` motions) yields when stable."""
        S, M = self.substeps, self.motions
        if not self.hindsight:
            return M * S
        # goal = end of motion m (1-based): rest, first-action end, (m - 1) earlier motions of
        # S states each, and the S - 1 sub-action ends of motion m
        return sum(2 + (m - 1) * S + (S - 1) for m in range(1, M + 1))


def object_extent(scene: Scene, context=None):
    """Largest side (m) of the bounding box of the object's rest lattice: a float, or with a
    batched ``context`` of a scene whose object size is per context (``Scene.lattice``) one
    per context ``(B,)``, so the motion ranges scale with each object."""
    if context is None or scene.lattice is None:
        return float(np.ptp(scene.rest_pos, axis=0).max())
    ctx = jax.tree.map(np.asarray, context)
    return np.ptp(scene.rest_positions(ctx, np, local=True), axis=-2).max(-1)  # pose-free


def _random_rotvec(key, shape, max_angle):
    ka, kt = jax.random.split(key)
    axis = jax.random.normal(ka, shape + (3,))
    axis = axis / jnp.maximum(jnp.linalg.norm(axis, axis=-1, keepdims=True), 1e-9)
    return axis * jax.random.uniform(kt, shape + (1,), maxval=max_angle)


@functools.partial(jax.jit, static_argnames=("max_angle", "independent_frac"))
def sample_motions(key, gripper_pos, extent, lo, hi, max_angle: float,
                   independent_frac: float):
    """Random displacements ``(B, G, 6)`` for grippers at ``gripper_pos (B, G, 3)``.

    Translation of the gripper set uniform in ``[lo, hi] · extent`` per axis (``lo``/``hi``
    (3,) fractions), rotation by up to ``max_angle`` rad about a random axis. With several
    grippers the set moves rigidly about its midpoint, plus an independent translation of up
    to ``independent_frac`` of the half range per gripper. ``extent``: a float or one per
    environment ``(B,)`` (m).
    """
    gp = jnp.asarray(gripper_pos, jnp.float32)
    B, G = gp.shape[:2]
    extent = jnp.asarray(extent, jnp.float32).reshape(-1, 1, 1)
    kt, kr, ki = jax.random.split(key, 3)
    lo, hi = jnp.asarray(lo, jnp.float32), jnp.asarray(hi, jnp.float32)
    t = jax.random.uniform(kt, (B, 1, 3), minval=lo, maxval=hi) * extent
    rv = _random_rotvec(kr, (B,), max_angle)  # (B, 3)
    if G > 1:
        mid = gp.mean(1, keepdims=True)
        off = gp - mid
        R = rotvec_to_matrix(rv)  # (B, 3, 3)
        t = t + jnp.einsum("bij,bgj->bgi", R, off) - off
        half = 0.5 * (hi - lo) * extent * independent_frac
        t = t + jax.random.uniform(ki, (B, G, 3), minval=-1.0, maxval=1.0) * half
    t = jnp.broadcast_to(t, (B, G, 3))
    return jnp.concatenate([t, jnp.broadcast_to(rv[:, None], (B, G, 3))], -1)


def posed_actions(scene: Scene, ctx, a: np.ndarray) -> np.ndarray:
    """Actions ``(B, G, 6)`` drawn in the object's own frame (the task's per-axis first-action
    range: the retraction tissue's -y is toward its anchor) -> world: translation and rotation
    vector turned by the context's yaw on the table (``Scene.pose``; exact at yaw 0, unchanged
    for a scene without a pose). The main motions are isotropic and need no turn."""
    pose = scene.pose(jax.tree.map(np.asarray, ctx), np)
    if pose is None:
        return a
    yaw = np.asarray(pose, np.float64)[:, 2, None, None]  # (B, 1, 1)
    a64 = np.asarray(a, np.float64)
    return np.concatenate([pose_vectors(a64[..., :3], yaw, np),
                           pose_vectors(a64[..., 3:], yaw, np)], -1).astype(a.dtype)


def relabel_action(pos_from, quat_from, pos_to, quat_to) -> np.ndarray:
    """The env action ``(..., G, 6)`` that moves grippers at poses ``pos_from (..., G, 3)`` /
    ``quat_from (..., G, 4)`` (w, x, y, z) to ``pos_to`` / ``quat_to``: the translation
    ``pos_to - pos_from`` and the world-frame rotation vector of ``quat_to ⊗ quat_from⁻¹``
    (``env.gripper_trajectory`` turns a gripper by left-multiplying its quaternion, about its
    own position)."""
    qf = np.asarray(quat_from, np.float64)
    conj = qf * np.array([1.0, -1.0, -1.0, -1.0])
    dq = quat_mul(np.asarray(quat_to, np.float64), conj, xp=np)
    rv = np.asarray(quat_to_rotvec(jnp.asarray(dq, jnp.float32)), np.float64)
    t = np.asarray(pos_to, np.float64) - np.asarray(pos_from, np.float64)
    return np.concatenate([t, rv], -1).astype(np.float32)


def _batch(task, scene, sim, cfg: ControllerDataConfig, key, B):
    """One batch of B walks -> dict of per-record arrays (pairs of unstable motions dropped).

    The walk's states in order: its rest start, the first action's end, then per motion its
    ``substeps - 1`` sub-action ends and its settled end. Pairs: see the module docstring."""
    kc, kp, kpm, km, kcam = jax.random.split(key, 5)
    ctx = jax.vmap(task.sample_context)(jax.random.split(kc, B))
    start = sim.reset(ctx)
    ext = object_extent(scene, ctx)
    G = scene.num_grippers
    pre_r = np.asarray(cfg.pre_translation_range or task.controller_pre_range, np.float32)
    gp0 = np.asarray(start.gripper_pos, np.float32)
    pre = sample_motions(kp, gp0, ext, pre_r[:, 0], pre_r[:, 1],
                         float(np.deg2rad(cfg.pre_max_rotation_deg)),
                         float(cfg.bimanual_independent_frac))
    use_pre = jax.random.uniform(kpm, (B,)) < cfg.pre_action_prob
    pre = np.asarray(jnp.where(use_pre[:, None, None], pre, 0.0), np.float32)
    pre = posed_actions(scene, ctx, pre)
    s1 = sim.step(start, pre)
    obs = cfg.observation
    S, f = cfg.substeps, cfg.translation_frac

    def look(k, particles):
        cloud, n = observe_batch(scene, obs, jax.random.split(k, B), particles, ctx)
        return cloud, n > 0

    # a walk state: (cloud, visible, gripper pos, gripper quat)
    walk = []
    if cfg.hindsight:
        walk.append(look(jax.random.fold_in(kcam, 1_000_003), start.particles)
                    + (np.asarray(start.gripper_pos), np.asarray(start.gripper_quat)))
    state, ok = s1, np.ones(B, bool)
    contact = np.asarray(s1.tool_contact, bool)
    first = None  # the start of the current motion, observed
    recs = {k: [] for k in ("current", "goal", "action", "grasp_points", "context_id",
                            "extra_tool_contact", "extra_substep", "extra_motion")}
    for m in range(cfg.motions):
        ck = jax.random.split(kcam if m == 0 else jax.random.fold_in(kcam, m), S + 1)
        gp = np.asarray(state.gripper_pos, np.float32)
        mot = np.asarray(sample_motions(km if m == 0 else jax.random.fold_in(km, m), gp, ext,
                                        np.full(3, -f, np.float32), np.full(3, f, np.float32),
                                        float(np.deg2rad(cfg.max_rotation_deg)),
                                        float(cfg.bimanual_independent_frac)), np.float32)
        seq = np.concatenate([np.repeat(mot[:, None] / S, S, 1),
                              np.zeros((B, cfg.settle_actions, G, 6), np.float32)], 1)
        fin, out = sim.rollout(state, seq)
        ok = ok & ~np.asarray(fin.unstable, bool)
        contact = contact | np.asarray(out.tool_contact, bool).any(1)
        here = [first or (look(ck[0], state.particles)
                          + (np.asarray(state.gripper_pos), np.asarray(state.gripper_quat)))]
        for i in range(1, S):
            here.append(look(ck[i], out.particles[:, i - 1])
                        + (np.asarray(out.gripper_pos[:, i - 1]),
                           np.asarray(out.gripper_quat[:, i - 1])))
        end = look(ck[S], fin.particles) + (np.asarray(fin.gripper_pos),
                                            np.asarray(fin.gripper_quat))
        target = end
        if cfg.goal_after_release:  # the pair's goal: the end state let go and settled
            let_go = sim.release(fin)
            cloud, vis = look(jax.random.fold_in(ck[S], 2_000_003), let_go.particles)
            target = (cloud, vis & ~np.asarray(let_go.unstable, bool)) + end[2:]
        if m == 0:
            walk.append(here[0])  # the first action's end
        currents = [(st, i) for i, st in enumerate(here)]
        if cfg.hindsight:
            currents = [(st, -1) for st in walk[:-1]] + currents
        for (cur, vis, cgp, cgq), sub in currents:
            good = ok & vis & target[1]
            recs["current"].append(cur[good])
            recs["goal"].append(target[0][good])
            recs["action"].append(relabel_action(cgp, cgq, target[2], target[3])[good])
            recs["grasp_points"].append(np.asarray(cgp, np.float32)[good])
            recs["context_id"].append(np.nonzero(good)[0].astype(np.int32))
            recs["extra_tool_contact"].append(contact[good].astype(np.float32))
            recs["extra_substep"].append(np.full(int(good.sum()), sub, np.float32))
            recs["extra_motion"].append(np.full(int(good.sum()), m, np.float32))
        walk.extend(here[1:] + [end])
        first, state = end, fin
    return {k: np.concatenate(v) for k, v in recs.items()}, int((~ok).sum())


@gin.configurable(module="diffdef_jax.data.controller")
def generate_controller_data(task: str, num: int, seed: int = 0, backend: str = "c",
                             cfg: ControllerDataConfig | None = None, progress: bool = True,
                             nthread: int | None = None) -> tuple[dict, dict]:
    """Simulate ``num`` (current, goal, action) records; returns ``(arrays, meta)`` of kind
    ``"controller"`` for ``store.write_dataset`` (without ``config``).

    Batch ``b`` draws everything from ``fold_in(key(seed), b)``; ``context_id`` is
    ``b * batch_size + index in the batch`` (records of one motion share it).
    """
    task = tasks.get(task)
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; expected one of {BACKENDS}")
    if not isinstance(num, (int, np.integer)) or num < 1:
        raise ValueError(f"num must be a positive int, got {num!r}")
    cfg = ControllerDataConfig() if cfg is None else cfg
    cfg.validate()
    if cfg.goal_after_release and not task.release_at_end:
        raise ValueError(f"ControllerDataConfig.goal_after_release needs a task whose servo "
                         f"lets go at the end; {task.name!r} does not (Task.release_at_end)")
    scene = task.build()
    sim = Simulator(scene, backend, nthread=nthread) if backend == "c" else Simulator(scene, "mjx")
    base = jax.random.key(seed)
    parts, have, dropped, b = [], 0, 0, 0
    bar = tqdm(total=num, disable=not progress, desc=f"controller data {task.name}", unit="rec")
    try:
        while have < num:
            walks = min(cfg.batch_size, max(1, math.ceil((num - have) / cfg.records_per_walk)))
            recs, bad = _batch(task, scene, sim, cfg, jax.random.fold_in(base, b), walks)
            recs["context_id"] = (recs["context_id"] + b * cfg.batch_size).astype(np.int32)
            dropped += bad
            b += 1
            if b > 10 * math.ceil(num / cfg.records_per_walk) + 10:
                raise RuntimeError(f"{task.name}: too many unstable motions ({dropped} dropped)")
            parts.append(recs)
            n = len(recs["current"])
            have += n
            bar.update(min(n, num - have + n))
    finally:
        bar.close()
        sim.close()
    arrays = {k: np.concatenate([p[k] for p in parts])[:num] for k in parts[0]}
    meta = {
        "kind": "controller", "task": task.name, "seed": int(seed),
        "counts": {"records": int(num), "batches": b, "unstable_walks_dropped": dropped},
        "meta": {"backend": backend, "clouds": "world frame, metres",
                 "action": "(G, 6): world translation (m) + rotation vector (rad) about each "
                           "gripper's position, from the current to the final gripper pose",
                 "object_extent_m": object_extent(scene),
                 "camera": dataclasses.asdict(task_camera(scene, cfg.observation))},
    }
    return arrays, meta


def dataset_config(task: str, num: int, seed: int, backend: str,
                   cfg: ControllerDataConfig | None = None) -> dict:
    """What identifies a controller dataset (arguments, configs, scene, gin bindings)."""
    task = tasks.get(task)
    cfg = ControllerDataConfig() if cfg is None else cfg
    return {
        "generator": "diffdef_jax.data.controller", "version": 1, "task": task.name,
        "num": int(num), "seed": int(seed), "backend": backend,
        "config": dataclasses.asdict(dataclasses.replace(cfg, obs=cfg.observation)),
        "scene_config": repr(task.build().cfg), "gin": gin.config_str(),
    }


def build_controller_dataset(task: str, out_dir: str | Path, *, num_samples: int, seed: int = 0,
                             backend: str = "c", log: Callable[[str], None] | None = None,
                             cfg: ControllerDataConfig | None = None, progress: bool = True,
                             nthread: int | None = None):
    """Generate (or reuse) the controller dataset in ``out_dir``; returns ``(arrays, manifest)``.

    The ``controller`` stage of ``diffdef experiment`` makes this call.
    """
    config = dataset_config(task, num_samples, seed, backend, cfg)
    build = lambda: generate_controller_data(task, num_samples, seed=seed, backend=backend,
                                             cfg=cfg, progress=progress, nthread=nthread)
    return store.ensure_dataset(out_dir, config, build, log=log)


def frame_scale(current, frame_size: float = 0.0):
    """The controller frame's scale for each cloud of ``current`` (..., N, 3): ``CLOUD_SCALE``
    (a float) when ``frame_size`` is 0, the fixed frame; otherwise the size frame, shape
    (..., 1, 1): ``frame_size / r`` with ``r`` the cloud's RMS distance to its mean, so every
    object enters the network at one size and its translations in the same units
    (``training_arrays``, ``eval.servo``). numpy and jax arrays alike."""
    if not frame_size:
        return CLOUD_SCALE
    mu = current.mean(axis=-2, keepdims=True)
    r = (((current - mu) ** 2).sum(axis=-1).mean(axis=-1) + 1e-18) ** 0.5
    return float(frame_size) / r[..., None, None]


def controller_frame(current, goal, scale=None):
    """The controller's input frame: both clouds shifted by the CURRENT cloud's mean and
    multiplied by ``scale`` (default ``CLOUD_SCALE``; an array of shape (..., 1, 1) scales each
    cloud pair by its own, ``frame_scale``); works on numpy and jax arrays.

    A shift keeps displacements (goal - current) unchanged and a fixed scale keeps them
    proportional to the metre-valued translation targets; without it the world-frame clouds
    (a few cm across, millimetre differences) leave a small PointConv too little signal to
    learn from in a short run.
    """
    s = CLOUD_SCALE if scale is None else scale
    mu = current.mean(axis=-2, keepdims=True)
    return (current - mu) * s, (goal - mu) * s


def training_arrays(arrays: dict, mask_k: int = 50, frame_size: float = 0.0) -> dict:
    """Controller dataset arrays -> the batch dict of ``models.deformernet.deformernet_loss``:
    ``current`` / ``goal`` in the controller frame (``controller_frame`` at
    ``frame_scale(current, frame_size)``), ``mask`` of the ``mask_k`` points nearest the
    grippers, ``translation`` (m; in the size frame metres times ``scale / CLOUD_SCALE``, the
    frame's own units), ``rotvec`` (rad)."""
    for k in ("current", "goal", "action", "grasp_points"):
        if k not in arrays:
            raise ValueError(f"controller dataset lacks field {k!r}")
    cur = np.asarray(arrays["current"], np.float32)
    k = min(mask_k, cur.shape[1])
    mask = np.asarray(manipulation_mask(cur, np.asarray(arrays["grasp_points"]), k), np.float32)
    act = np.asarray(arrays["action"], np.float32)
    scale = frame_scale(cur, frame_size)
    cur_f, goal_f = controller_frame(cur, np.asarray(arrays["goal"], np.float32), scale)
    t = (act[..., :3] * (scale / CLOUD_SCALE)).astype(np.float32)  # x 1 in the fixed frame
    return {"current": cur_f.astype(np.float32), "mask": mask, "goal": goal_f.astype(np.float32),
            "translation": t, "rotvec": act[..., 3:]}
