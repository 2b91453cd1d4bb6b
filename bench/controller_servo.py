"""DeformerNet inference latency and the wall time of a closed-loop servo evaluation.

Usage: python bench/controller_servo.py [--quick] [--task retraction] [--backends mjx c]
       [--contexts 100] [--out bench/results]

Measures, on whatever device JAX picks (jax.devices() is recorded):
- controller inference latency (observation -> clipped (G, 6) action, incl. the manipulation
  mask and the controller frame) at batch 1 and batch 100, the original's DeformerNet sizes
  (docs/design.md) and 512-point clouds (median of repeated calls after a warm-up; compile
  time reported apart);
- the wall time of a ``--contexts``-context closed-loop evaluation (``eval.servo
  .evaluate_closed_loop``: reset, observe, predict, execute, re-plan) per backend: "mjx" (the
  whole plan loop of a batch is one jitted program; the GPU path) and "c" (MuJoCo C, the CPU
  path). The controller is untrained (timing does not depend on the weights) and the stop
  tests are disabled, so every environment runs the full plan budget (6 retraction / 10
  packaging plans): a fixed, worst-case workload. MJX is timed twice: the first call includes
  the compile, the second is the steady state.
``--quick``: tiny model, 64-point clouds, 10 contexts, 2 plans (smoke run).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "src"))

from diffdef_jax.atomic import write_json, write_text  # noqa: E402
from diffdef_jax.eval import servo as S  # noqa: E402
from diffdef_jax.models.deformernet import DeformerNet  # noqa: E402
from diffdef_jax.sim import tasks  # noqa: E402
from diffdef_jax.sim.observe import ObsConfig, observe_batch  # noqa: E402

TINY = dict(hidden=(32, 16), num_points=(32, 8), num_neighbors=(8, 8), mlps=((16,), (16,)),
            global_mlp=(32,), translation_gain=10.0)


def latency(model, cfg: S.ServoConfig, batch: int, num_points: int, G: int, reps: int) -> dict:
    fn, state = S._policy_fn(model, cfg)
    k1, k2, k3 = jax.random.split(jax.random.key(0), 3)
    cloud = jax.random.uniform(k1, (batch, num_points, 3), jnp.float32, 0.0, 0.06)
    goal = jax.random.uniform(k2, (batch, num_points, 3), jnp.float32, 0.0, 0.06)
    grip = jax.random.uniform(k3, (batch, G, 3), jnp.float32, 0.0, 0.06)
    t0 = time.perf_counter()
    jax.block_until_ready(fn(state, cloud, goal, grip))
    first = time.perf_counter() - t0
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(state, cloud, goal, grip))
        ts.append(time.perf_counter() - t0)
    med = float(np.median(ts))
    return {"batch": batch, "median_s": med, "min_s": float(np.min(ts)),
            "per_sample_ms": 1000 * med / batch, "first_call_s": first, "reps": reps}


def closed_loop(task, model, cfg, contexts: int, backend: str, batch_size: int) -> dict:
    scene = S.task_scene(task)
    ctx = jax.vmap(tasks.get(task).sample_context)(
        jax.random.split(jax.random.key(7), contexts))
    vec, _ = scene.task.context_vector(ctx)
    # goals: the rest-state observation displaced by 1.5 cm (timing only)
    from diffdef_jax.sim.backends import Simulator

    sim = Simulator(scene, "c")
    try:
        start = sim.reset(jax.tree.map(lambda x: x[:1], ctx))
    finally:
        sim.close()
    g, _ = observe_batch(scene, cfg.obs, jax.random.split(jax.random.key(1), 1),
                           start.particles, jax.tree.map(lambda x: x[:1], ctx))
    goals = np.repeat(g + np.array([0.0, -0.015, 0.005], np.float32), contexts, 0)
    out = {}
    for run in (("first", "second") if backend == "mjx" else ("first",)):
        t0 = time.perf_counter()
        r = S.evaluate_closed_loop(task, model, {"context_params": vec}, goals,
                                   backend=backend, key=jax.random.key(0), batch_size=batch_size,
                                   cfg=cfg)
        out[f"{run}_call_s"] = time.perf_counter() - t0
    out.update(backend=backend, contexts=contexts, batch_size=batch_size,
               plans=int(cfg.resolved(task).max_plans),
               plans_executed=int(np.sum(r["num_plans"])),
               unstable=int(np.sum(r["unstable"])))
    steady = out.get("second_call_s", out["first_call_s"])
    out["env_plans_per_s"] = out["plans_executed"] / steady
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--task", default="retraction", choices=("retraction", "packaging"))
    ap.add_argument("--backends", nargs="+", default=["mjx", "c"], choices=S.BACKENDS)
    ap.add_argument("--contexts", type=int, default=None)
    ap.add_argument("--batch-size", type=int, default=None, help="envs per servo batch")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results"))
    args = ap.parse_args(argv)
    quick = args.quick
    G = 2 if args.task == "packaging" else 1
    n_pts = 64 if quick else 512
    obs = ObsConfig(num_points=n_pts, subdiv=2 if quick else 5)
    model = DeformerNet(num_grippers=G, **(TINY if quick else {"translation_gain": 10.0}))
    cfg = S.ServoConfig(obs=obs, stop_translation=0.0, stop_chamfer=0.0,
                        max_plans=2 if quick else None)
    contexts = args.contexts or (10 if quick else 100)
    bsz = args.batch_size or (contexts if quick else 25)
    dev = jax.devices()[0]
    print(f"devices: {jax.devices()}", flush=True)
    lat = [latency(model, cfg.resolved(args.task), b, n_pts, G, reps=5 if quick else 20)
           for b in (1, 100)]
    for x in lat:
        print(f"latency batch {x['batch']}: {x['median_s'] * 1000:.2f} ms", flush=True)
    loops = []
    for be in args.backends:
        print(f"closed loop {be}: {contexts} contexts ...", flush=True)
        loops.append(closed_loop(args.task, model, cfg, contexts, be, bsz))
        print(loops[-1], flush=True)
    res = {"device": {"platform": dev.platform, "kind": dev.device_kind,
                      "count": jax.device_count()},
           "quick": quick, "task": args.task, "num_points": n_pts,
           "model": model.config, "servo_config": dataclasses.asdict(cfg.resolved(args.task)),
           "load_avg": os.getloadavg(), "latency": lat, "closed_loop": loops,
           "command": "python bench/controller_servo.py" + (" --quick" if quick else "")}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "controller_servo.json", res)
    lines = [f"# DeformerNet latency and closed-loop servo ({dev.platform}, {dev.device_kind}"
             f"{', quick' if quick else ''})", "",
             f"Task {args.task}, {n_pts}-point clouds, load average "
             f"{res['load_avg'][0]:.1f} at the end. Command: `{res['command']}`.", "",
             "| what | median (ms) | per sample (ms) | first call incl. compile (s) |",
             "|---|---|---|---|"]
    lines += [f"| inference batch {x['batch']} | {x['median_s'] * 1000:.2f} | "
              f"{x['per_sample_ms']:.3f} | {x['first_call_s']:.1f} |" for x in lat]
    lines += ["", "| closed loop | contexts | plans each | first call (s) | steady (s) | "
              "env-plans/s | unstable |", "|---|---|---|---|---|---|---|"]
    for x in loops:
        steady = x.get("second_call_s")
        lines.append(f"| {x['backend']} | {x['contexts']} | {x['plans']} | "
                     f"{x['first_call_s']:.1f} | {'' if steady is None else f'{steady:.1f}'} | "
                     f"{x['env_plans_per_s']:.2f} | {x['unstable']} |")
    write_text(out / "controller_servo.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
