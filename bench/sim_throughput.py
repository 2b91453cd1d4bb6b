"""Simulator throughput: env-steps/s for both scenes and both backends, in one run.

    python bench/sim_throughput.py            # CPU: B = 1, 8, 32, 128 + MJX variants
    python bench/sim_throughput.py --quick    # smoke run: B = 1, 8, one action, no variants
    python bench/sim_throughput.py --gpu      # also MJX at B = 1024, 4096 (run on a GPU)

Rows: MuJoCo C single-thread ``mj_step`` loop (the reference: the same settled start states and
per-step gripper targets as the batched rows, one environment after another), MuJoCo C
``mujoco.rollout`` with 1 and 2 threads (``Simulator(backend="c")``, the CPU data path), MJX
``jit(vmap(scan))`` (compile time separately). An env-step is one physics
step of one environment. Ratios: MJX / C single-thread and C 2-thread per core / C 1-thread.
The MJX rows use ``sim.mjx_step.make_step`` (mjx.step minus the terms that are zero or
constant for particle lattices); the variant "stock mjx.step" is the same rollout on MJX's own
step. MJX variants (B = 32, tasks in ``--variant-tasks``; ``--no-variants`` skips them) use
supported model options only, to see where MJX time goes: no ``max_contact_points`` cap,
fewer CG iterations, contacts disabled, equality
constraints disabled (the last two change the physics: profiling only).
Writes bench/results/sim_throughput.{json,md} (atomically).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from diffdef_jax.atomic import write_json, write_text
from diffdef_jax.sim import env
from diffdef_jax.sim.backends import Simulator
from diffdef_jax.sim.scene import build_scene
from diffdef_jax.sim.tasks import task_module

HERE = os.path.dirname(os.path.abspath(__file__))


def _contexts(sc, B, seed=0):
    mod = task_module(sc.task)
    return jax.vmap(lambda k: mod.sample_context(k, sc.cfg))(
        jax.random.split(jax.random.key(seed), B))


def _actions(sc, B, A, seed=1):
    rng = np.random.default_rng(seed)
    a = rng.uniform(-0.015, 0.015, (B, A, sc.num_grippers, 6)).astype(np.float32)
    a[..., 2] = np.abs(a[..., 2])
    a[..., 3:] *= 10
    return a


def bench_c_loop(sc, A, n_env=8):
    """The reference: a plain single-thread ``mj_step`` loop doing the data path's exact work.

    The first ``n_env`` environments of the B-env runs (same settled start states, same
    per-step gripper mocap targets as ``Simulator.rollout``), one after another in one MjData.
    """
    m = sc.mj_model
    d = mujoco.MjData(m)
    sim = Simulator(sc, "c", nthread=1)
    s = sim.reset(_contexts(sc, n_env))
    sim.close()
    a = _actions(sc, n_env, A)
    K, gid = sc.steps_per_action, sc.gripper_mocap_ids
    plans = []  # per env: the (A*K, G, .) mocap targets, computed outside the timed loop
    for b in range(n_env):
        pos, quat, ps, qs = s.gripper_pos[b], s.gripper_quat[b], [], []
        for k in range(A):
            p, q = env.gripper_trajectory(pos, quat, a[b, k].astype(np.float64), K, xp=np)
            ps.append(p)
            qs.append(q)
            pos, quat = p[-1], q[-1]
        plans.append((np.concatenate(ps), np.concatenate(qs)))
    best, nan = 1e9, False
    for _ in range(2):
        t0 = time.perf_counter()
        for b in range(n_env):
            mujoco.mj_resetData(m, d)
            d.qpos[:], d.qvel[:], d.time = s.qpos[b], s.qvel[b], s.time[b]
            d.mocap_pos[:], d.mocap_quat[:] = s.mocap_pos[b], s.mocap_quat[b]
            d.eq_active[:] = s.eq_active[b]
            gp, gq = plans[b]
            for k in range(A * K):
                d.mocap_pos[gid] = gp[k]
                d.mocap_quat[gid] = gq[k]
                mujoco.mj_step(m, d)
            nan |= bool(np.isnan(d.qpos).any())
        best = min(best, time.perf_counter() - t0)
    return dict(backend="C mj_step loop", B=1, threads=1,
                env_steps_per_s=n_env * A * K / best, nan=nan)


def bench_c(sc, B, A, nthread):
    sim = Simulator(sc, "c", nthread=nthread)
    s = sim.reset(_contexts(sc, B))
    a = _actions(sc, B, A)
    best = 1e9
    for _ in range(2):
        t0 = time.perf_counter()
        s2, _ = sim.rollout(s, a)
        best = min(best, time.perf_counter() - t0)
    sim.close()
    n = B * A * sc.steps_per_action
    return dict(backend=f"C rollout nthread={nthread}", B=B, threads=nthread,
                env_steps_per_s=n / best, nan=bool(s2.unstable.any()))


def bench_mjx(sc, B, A, label="MJX jit(vmap(scan))"):
    ctx = _contexts(sc, B)
    s = jax.vmap(lambda c: env.initial_state(sc, c))(ctx)  # unsettled start: no extra compile
    a = jnp.asarray(_actions(sc, B, A))
    f = env.compiled(sc, "rollout", True)
    t0 = time.perf_counter()
    fc = f.lower(s, a).compile()
    comp = time.perf_counter() - t0
    times = []
    for _ in range(2 if B <= 32 else 1):
        t0 = time.perf_counter()
        s2, _ = fc(s, a)
        jax.block_until_ready(s2.qpos)
        times.append(time.perf_counter() - t0)
    n = B * A * sc.steps_per_action
    return dict(backend=label, B=B, threads=None, env_steps_per_s=n / min(times),
                compile_s=comp, nan=bool(np.asarray(s2.unstable).any()),
                device=str(jax.devices()[0].platform))


def _variant_scene(task, **phys):
    base = build_scene(task).cfg
    return build_scene(task, dataclasses.replace(
        base, physics=dataclasses.replace(base.physics, **phys)))


def run(args, on_row=lambda rows: None):
    """All measurements; ``on_row(rows)`` is called after each one (incremental results)."""
    rows = []
    batches = [1, 8] if args.quick else [1, 8, 32, 128]
    if args.gpu:
        batches += [1024, 4096]
    if args.batches:
        batches = args.batches
    A = 1 if args.quick else 2
    for task in args.tasks:
        sc = build_scene(task)
        info = dict(task=task, nv=sc.mj_model.nv, ntendon=sc.mj_model.ntendon,
                    neq=sc.mj_model.neq, particles=sc.num_particles)
        print("scene", info, flush=True)
        if "c" in args.backends:
            ref = bench_c_loop(sc, A)
            rows.append({**info, **ref})
            print(rows[-1], flush=True)
            on_row(rows)
        for B in batches:
            if "c" in args.backends and B <= 1024:
                for nt in (1, 2):
                    rows.append({**info, **bench_c(sc, B, A, nt)})
                    print(rows[-1], flush=True)
                    on_row(rows)
            if "mjx" in args.backends:
                rows.append({**info, **bench_mjx(sc, B, A)})
                print(rows[-1], flush=True)
                on_row(rows)
    for task in args.tasks:
        if not (args.variants and not args.quick and "mjx" in args.backends
                and task in args.variant_tasks):
            continue
        sc = build_scene(task)
        info = dict(task=task, nv=sc.mj_model.nv, ntendon=sc.mj_model.ntendon,
                    neq=sc.mj_model.neq, particles=sc.num_particles)
        dis = mujoco.mjtDisableBit
        variants = {
            "no max_contact_points cap": dict(max_contact_points=0),
            "CG iterations 5 / ls 5": dict(iterations=5, ls_iterations=5),
        }
        for name, kw in variants.items():
            rows.append({**info, **bench_mjx(_variant_scene(task, **kw), 32, A,
                                             f"MJX variant: {name}")})
            print(rows[-1], flush=True)
            on_row(rows)
        stock = build_scene(task)  # a fresh Scene: its own compile cache
        real = env.physics_step
        env.physics_step = lambda scene, stock=stock, real=real: (
            mjx.step if scene is stock else real(scene))
        try:
            rows.append({**info, **bench_mjx(stock, 32, A, "MJX variant: stock mjx.step")})
        finally:
            env.physics_step = real
        print(rows[-1], flush=True)
        on_row(rows)
        for name, bit in (("contacts disabled", dis.mjDSBL_CONTACT),
                          ("equality disabled", dis.mjDSBL_EQUALITY)):
            vs = build_scene(task)
            vs.mj_model.opt.disableflags |= int(bit)  # profiling only: changes physics
            rows.append({**info, **bench_mjx(vs, 32, A, f"MJX variant: {name}")})
            print(rows[-1], flush=True)
            on_row(rows)
    return rows


def _ratios(rows):
    out = []
    for task in sorted({r["task"] for r in rows}):
        rs = [r for r in rows if r["task"] == task]
        ref = next((r["env_steps_per_s"] for r in rs if r["backend"] == "C mj_step loop"), None)
        c1 = {r["B"]: r["env_steps_per_s"] for r in rs if r["backend"] == "C rollout nthread=1"}
        c2 = {r["B"]: r["env_steps_per_s"] for r in rs if r["backend"] == "C rollout nthread=2"}
        mj = {r["B"]: r["env_steps_per_s"] for r in rs if r["backend"] == "MJX jit(vmap(scan))"}
        for B in sorted(set(mj) | set(c2)):
            out.append(dict(task=task, B=B,
                            mjx_over_c1=(mj[B] / ref) if ref and B in mj else None,
                            c2_per_core_over_c1=(c2[B] / 2 / ref) if ref and B in c2 else None,
                            c2_over_c1_rollout=(c2[B] / c1[B]) if B in c1 and B in c2 else None))
    return out


def _md(rows, ratios, meta):
    f = lambda x, d=0: "" if x is None else (f"{x:,.{d}f}")
    lines = ["# Simulator throughput", "",
             f"Run: `{meta['command']}` on {meta['host']} ({meta['cpus']} CPUs), "
             f"jax {meta['jax']} ({meta['device']}), mujoco {meta['mujoco']}, {meta['date']}.",
             "", meta["note"] + f" Load average (1, 5, 15 min) at write: {meta['load_avg']}."
             + (" PARTIAL: the run was still going." if meta["partial"] else ""), "",
             "| task | backend | B | env-steps/s | compile s | NaN/unstable |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['task']} | {r['backend']} | {r['B']} | {f(r['env_steps_per_s'])} | "
                     f"{f(r.get('compile_s'), 1)} | {r['nan']} |")
    lines += ["", "Ratios against MuJoCo C single-thread (`mj_step` loop, same model):", "",
              "| task | B | MJX / C 1-thread | C 2-thread per core / C 1-thread | "
              "C rollout 2 / 1 threads |", "|---|---|---|---|---|"]
    for r in ratios:
        lines.append(f"| {r['task']} | {r['B']} | {f(r['mjx_over_c1'], 3)} | "
                     f"{f(r['c2_per_core_over_c1'], 2)} | {f(r['c2_over_c1_rollout'], 2)} |")
    return "\n".join(lines) + "\n"


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--gpu", action="store_true", help="add MJX rows at B = 1024, 4096")
    p.add_argument("--tasks", nargs="+", default=["retraction", "packaging"])
    p.add_argument("--backends", nargs="+", default=["c", "mjx"])
    p.add_argument("--batches", nargs="+", type=int, help="override the batch sizes")
    p.add_argument("--variant-tasks", nargs="+", default=["retraction"],
                   help="tasks that get the MJX variant rows")
    p.add_argument("--no-variants", dest="variants", action="store_false")
    p.add_argument("--out", default=os.path.join(HERE, "results", "sim_throughput"))
    p.add_argument("--note", default="The 2-core CPU was shared with other jobs during this "
                   "run: numbers are noisy lower bounds.")
    args = p.parse_args()
    rows = run(args, on_row=lambda rows: _write(args, rows, partial=True))
    print(_write(args, rows, partial=False))


def _write(args, rows, partial):
    ratios = _ratios(rows)
    meta = dict(command="python bench/sim_throughput.py " + " ".join(
        a for a in os.sys.argv[1:]), host=platform.node(), cpus=os.cpu_count(),
        jax=jax.__version__, device=str(jax.devices()[0]), mujoco=mujoco.__version__,
        date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), note=args.note,
        load_avg=os.getloadavg(), partial=partial)
    md = _md(rows, ratios, meta)
    write_json(args.out + ".json", dict(meta=meta, rows=rows, ratios=ratios))
    write_text(args.out + ".md", md)
    return md


if __name__ == "__main__":
    main()
