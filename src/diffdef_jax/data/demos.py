"""Demonstration datasets: contexts -> expert rollouts -> camera clouds -> a dataset on disk.

``generate_demos(task, num, split=..., seed=..., backend=...)`` returns ``(arrays, meta)`` in
the ``store`` schema of kind ``"demos"`` (training: one record per context and strategy) or
``"demos_test"`` (one record per unseen context holding the goal of EVERY strategy).
``make_demos(out, ...)`` writes it through ``store.ensure_dataset``: re-running with the same
arguments and configuration reuses the finished dataset.

Order and determinism (see ``splits``): context ``i`` of a split is drawn from
``splits.context_key(seed, split, i, attempt)``; when the expert fails on any strategy the
context is drawn again with ``attempt + 1``. Training demo ``j`` is strategy ``j % K`` of
context ``j // K`` (K strategies per context; packaging: one demo per context with the strategy
drawn from the context key), so datasets of 10, 100 and 1000 demos are nested prefixes. The
camera keys derive from the context key. Clouds are world-frame metres (no normalisation: that
is the learner's job, see ``diffdef_jax.normalize``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

import gin
import jax
import jax.numpy as jnp
import numpy as np

from diffdef_jax.data import splits, store
from diffdef_jax.rows import fixed_batch, take_rows
from diffdef_jax.sim import tasks
from diffdef_jax.sim.backends import Simulator
from diffdef_jax.sim.experts import make_expert
from diffdef_jax.sim.observe import ObsConfig, scene_clouds, task_camera

SPLITS = ("train", "validation", "test")


@gin.configurable(module="diffdef_jax.data.demos")
@dataclasses.dataclass(frozen=True)
class DemoConfig:
    """Batching settings of demo generation and the observation it records.

    ``batch_size``: contexts simulated together; ``max_attempts``: draws per context before
    giving up; ``obs``: the camera and cloud settings (None: the gin-configured ``ObsConfig()``).
    """

    batch_size: int = 64
    max_attempts: int = 30
    obs: ObsConfig | None = None

    @property
    def observation(self) -> ObsConfig:
        return (self.obs or ObsConfig()).validate()

    def validate(self) -> None:
        for name in ("batch_size", "max_attempts"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise ValueError(f"DemoConfig.{name} must be a positive int, got {v!r}")
        self.observation  # noqa: B018  (validates the observation settings)


_SAMPLERS: dict = {}


def sample_contexts(task: tasks.Task, keys, size: int):
    """``vmap(sample_context)`` over ``keys`` in fixed-size padded chunks (``fixed_batch``).

    The jitted sampler is cached per task and gin configuration: ``sample_context`` reads the
    gin-bound context ranges when it is traced, so a sampler traced under one configuration
    would draw another configuration's contexts from its old ranges."""
    k = (task.name, gin.config_str())
    if k not in _SAMPLERS:
        _SAMPLERS[k] = jax.jit(jax.vmap(task.sample_context))
    out = fixed_batch(_SAMPLERS[k], size, keys)
    return jax.tree.map(jnp.asarray, out)


def _strategies(task: tasks.Task, split: str, expert, key) -> list[int]:
    """Strategies demonstrated for one context (all of them for the validation and test
    splits)."""
    K = expert.num_strategies
    if split != "train" or task.demo_every_strategy:
        return list(range(K))
    # one demo per context, the strategy drawn from the context key
    return [int(jax.random.randint(jax.random.fold_in(key, 7), (), 0, K))]


def _simulate_contexts(task, split, seed, indices, sim, expert, cfg, progress):
    """Simulate contexts ``indices`` until every strategy succeeds; returns one dict per context
    (in ``indices`` order) and the number of draws used."""
    scene = sim.scene
    obs = cfg.observation
    attempts = {int(i): 0 for i in indices}
    done: dict[int, dict] = {}
    pending = [int(i) for i in indices]
    draws = 0
    while pending:
        batch = pending[: cfg.batch_size]
        keys = jnp.stack([splits.context_key(seed, split, i, attempts[i]) for i in batch])
        draws += len(batch)
        ctx = sample_contexts(task, keys, cfg.batch_size)
        start = sim.reset(ctx)
        strat = [_strategies(task, split, expert, k) for k in keys]
        results = {}
        ok = np.ones(len(batch), bool)
        for s in sorted({x for st in strat for x in st}):
            need = np.array([s in st for st in strat])
            sub = np.nonzero(need)[0]
            r = expert(sim, take_rows(start, sub), s)  # only the contexts that demonstrate s
            results[s] = (r, {int(b): j for j, b in enumerate(sub)})
            ok[sub] &= r.success
        ok &= ~np.asarray(start.unstable)
        k_start = jax.vmap(lambda k: jax.random.fold_in(k, 1))(keys)
        c_obj0, c_ctx, nvis0 = scene_clouds(scene, obs, k_start, start.particles, ctx,
                                            cfg.batch_size)
        goal_clouds = {}
        for s, (r, pos) in results.items():
            sub = np.array(sorted(pos, key=pos.get))
            k_goal = jax.vmap(lambda k, s=s: jax.random.fold_in(jax.random.fold_in(k, 2), s))(
                keys[sub])
            goal_clouds[s] = scene_clouds(scene, obs, k_goal, r.final.particles,
                                          take_rows(ctx, sub), cfg.batch_size)
        cvec, names = task.context_vector(ctx)
        for b, i in enumerate(batch):
            vis_ok = nvis0[b] > 0 and all(
                goal_clouds[s][2][results[s][1][b]] > 0 for s in strat[b])
            if not (ok[b] and vis_ok):
                attempts[i] += 1
                if attempts[i] >= cfg.max_attempts:
                    raise RuntimeError(
                        f"{task.name}: the expert failed on context {i} of split {split!r} in "
                        f"{cfg.max_attempts} draws; check the scene / expert configuration")
                continue
            rec = {
                "context_id": i, "attempts": attempts[i], "context_params": cvec[b],
                "current": c_obj0[b], "context": c_ctx[b],
                "start_particles": np.asarray(start.particles[b], np.float32),
                "strategies": strat[b], "goal": [], "goal_particles": [], "mode": [],
                "mode_value": [], "actions": [], "metrics": [],
            }
            for s in strat[b]:
                r, pos = results[s]
                j = pos[b]
                rec["goal"].append(goal_clouds[s][0][j])
                rec["goal_particles"].append(np.asarray(r.final.particles[j], np.float32))
                rec["mode"].append(int(r.mode[j]))
                rec["mode_value"].append(float(r.mode_value[j]))
                rec["actions"].append(r.actions[j])
                rec["metrics"].append({k: float(v[j]) for k, v in r.metrics.items()})
            done[i] = rec
            if progress is not None:
                progress(len(strat[b]) if split == "train" else 1)
        pending = [i for i in pending if i not in done]
    return [done[int(i)] for i in indices], draws, names


@gin.configurable(module="diffdef_jax.data.demos")
def generate_demos(
    task: str,
    num: int,
    split: str = "train",
    seed: int = 0,
    backend: str = "c",
    cfg: DemoConfig | None = None,
    progress: Callable[[int], None] | None = None,
    nthread: int | None = None,
) -> tuple[dict[str, np.ndarray], dict]:
    """Simulate ``num`` training demos (``split="train"``) or ``num`` test / validation contexts
    with every mode's goal (``split="test"`` / ``"validation"``); returns ``(arrays, meta)`` for
    ``store.write_dataset`` (without ``config``). ``progress(k)`` is called as records complete."""
    task = tasks.get(task)
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; expected one of {SPLITS}")
    if not isinstance(num, (int, np.integer)) or num < 1:
        raise ValueError(f"num must be a positive int, got {num!r}")
    cfg = DemoConfig() if cfg is None else cfg
    cfg.validate()
    scene = task.build()
    expert = make_expert(task)
    cam = task_camera(scene, cfg.observation)
    sim = Simulator(scene, backend, nthread=nthread) if backend == "c" else Simulator(scene,
                                                                                       backend)
    try:
        if split == "train":
            per = expert.num_strategies if task.demo_every_strategy else 1
            n_ctx = splits.contexts_for_demos(num, per)
        else:
            n_ctx = num
        recs, draws, names = _simulate_contexts(task, split, seed, list(range(n_ctx)), sim,
                                                expert, cfg, progress)
    finally:
        sim.close()
    arrays = _pack(recs, split, num)
    meta = {
        "kind": "demos" if split == "train" else "demos_test",
        "task": task.name, "seed": int(seed),
        "counts": {"records": int(len(arrays["context_id"])), "contexts": len(recs),
                   "draws": int(draws), "strategies": int(expert.num_strategies)},
        "meta": {"context_param_names": names, "split": split, "backend": backend,
                 "clouds": "world frame, metres", "camera": dataclasses.asdict(cam),
                 "mode_value": task.mode_value_label},
    }
    return arrays, meta


def _pack(recs: list[dict], split: str, num: int) -> dict[str, np.ndarray]:
    f32 = lambda x: np.asarray(x, np.float32)
    metric_names = sorted(recs[0]["metrics"][0])
    if split == "train":
        rows = [(r, k) for r in recs for k in range(len(r["strategies"]))][:num]
        out = {
            "current": f32([r["current"] for r, _ in rows]),
            "context": f32([r["context"] for r, _ in rows]),
            "goal": f32([r["goal"][k] for r, k in rows]),
            "start_particles": f32([r["start_particles"] for r, _ in rows]),
            "goal_particles": f32([r["goal_particles"][k] for r, k in rows]),
            "context_params": f32([r["context_params"] for r, _ in rows]),
            "mode": np.asarray([r["mode"][k] for r, k in rows], np.int32),
            "mode_value": f32([r["mode_value"][k] for r, k in rows]),
            "context_id": np.asarray([r["context_id"] for r, _ in rows], np.int32),
            "actions": f32([r["actions"][k] for r, k in rows]),
        }
        for m in metric_names:
            out[f"metric_{m}"] = f32([r["metrics"][k][m] for r, k in rows])
        return out
    out = {
        "current": f32([r["current"] for r in recs]),
        "context": f32([r["context"] for r in recs]),
        "goals": f32([r["goal"] for r in recs]),
        "start_particles": f32([r["start_particles"] for r in recs]),
        "goal_particles": f32([r["goal_particles"] for r in recs]),
        "context_params": f32([r["context_params"] for r in recs]),
        "modes": np.asarray([r["mode"] for r in recs], np.int32),
        "mode_values": f32([r["mode_value"] for r in recs]),
        "context_id": np.asarray([r["context_id"] for r in recs], np.int32),
        "actions": f32([r["actions"] for r in recs]),
    }
    for m in metric_names:
        out[f"metric_{m}"] = f32([[mm[m] for mm in r["metrics"]] for r in recs])
    return out


def dataset_config(task: str, num: int, split: str, seed: int, backend: str,
                   cfg: DemoConfig | None = None) -> dict:
    """What identifies a demo dataset: arguments, demo/scene/expert configs and gin bindings."""
    task = tasks.get(task)
    cfg = DemoConfig() if cfg is None else cfg
    scene = task.build()
    return {
        "generator": "diffdef_jax.data.demos", "version": 2,
        "task": task.name, "num": int(num), "split": split, "seed": int(seed),
        "backend": backend,
        "demo_config": dataclasses.asdict(dataclasses.replace(cfg, obs=cfg.observation)),
        "scene_config": repr(scene.cfg),
        "expert": repr(make_expert(task)),
        "gin": gin.config_str(),
    }


def record_bytes(task: str, split: str = "train", cfg: DemoConfig | None = None) -> int:
    """Bytes one record of a ``split`` dataset takes in memory while it is generated, about:
    its clouds and particle states (float32; a test record holds every mode's goal) twice --
    the simulated records and the packed arrays exist together -- a lower bound (the actions,
    context parameters and metrics are left out)."""
    task = tasks.get(task)
    cfg = DemoConfig() if cfg is None else cfg
    obs = cfg.observation
    scene = task.build()
    modes = 1 if split == "train" else make_expert(task).num_strategies
    floats = 3 * (obs.num_points + obs.context_points + modes * obs.num_points
                  + (1 + modes) * scene.num_particles)
    return 2 * 4 * floats


def make_demos(
    out: str | Path, task: str, num: int, split: str = "train", seed: int = 0,
    backend: str = "c", cfg: DemoConfig | None = None, progress=None, log=None,
    nthread: int | None = None, replace: bool = True,
):
    """Generate (or reuse) the dataset in ``out``; returns ``(arrays, manifest)``.
    ``replace=False``: a dataset of other arguments in ``out`` is refused
    (``store.check_replace``) instead of rebuilt."""
    config = dataset_config(task, num, split, seed, backend, cfg)
    build = lambda: generate_demos(task, num, split=split, seed=seed, backend=backend, cfg=cfg,
                                   progress=progress, nthread=nthread)
    return store.ensure_dataset(out, config, build, log=log, replace=replace)
