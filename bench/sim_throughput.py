"""Simulator throughput: env-steps/s for both scenes and both backends, in one run.

    python bench/sim_throughput.py            # CPU: B = 1, 8, 32, 128 + MJX variants
    python bench/sim_throughput.py --quick    # smoke run: packaging, B = 2, one action, one device
    python bench/sim_throughput.py --gpu      # also MJX at B = 1024, 4096 (run on a GPU)

Rows, per scene and batch size B (an env-step is one physics step of one environment):

* ``C mj_step loop``: the reference, MuJoCo C single-thread. A plain ``mj_step`` loop over the
  SAME B settled start states and per-step gripper targets as the batched rows, one environment
  after another in one MjData (B <= 32; larger B use the first 32 of them).
* ``C rollout nthread=1 / 2``: ``Simulator(backend="c")`` (``mujoco.rollout``), the CPU data path.
  These three rows are timed round-robin, best of 3 each.
* ``MJX jit(vmap(scan))``: ``env.rollout`` on one JAX device (compile time separately), from the
  same settled states in float32.
* ``MJX shard_map over N CPU devices``: ``parallel.sharded_rollout``, the env axis split over N
  XLA host devices (``--cpu-devices N``, default ``os.cpu_count()``; set before JAX starts).
* ``C mj_step loop, 2 processes at once``: two copies of the reference loop running
  concurrently, throughput per process: what one core delivers when both cores work, i.e. the
  machine's ceiling for any 2-thread data path (``--no-ceiling`` skips it).

Ratios use the reference at the same B. The MJX rows use ``sim.mjx_step.make_step``; the variant
"stock mjx.step" is the same rollout on MJX's own step. MJX variants (B = ``--variant-batch``,
default 32, tasks in ``--variant-tasks``; ``--no-variants`` skips them) use model options to see
where MJX time goes: no ``max_contact_points`` cap, fewer CG iterations, contacts disabled, equality
constraints disabled (the last two change the physics: profiling only).
Writes bench/results/sim_throughput.{json,md} (atomically).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import multiprocessing
import os
import platform
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from diffdef_jax import parallel
from diffdef_jax.atomic import write_json, write_text
from diffdef_jax.sim import build_scene, env, tasks
from diffdef_jax.sim.backends import Simulator

HERE = os.path.dirname(os.path.abspath(__file__))


def _contexts(sc, B, seed=0):
    mod = tasks.get(sc.task)
    return jax.vmap(lambda k: mod.sample_context(k, sc.cfg))(
        jax.random.split(jax.random.key(seed), B))


def _actions(sc, B, A, seed=1):
    rng = np.random.default_rng(seed)
    a = rng.uniform(-0.015, 0.015, (B, A, sc.num_grippers, 6)).astype(np.float32)
    a[..., 2] = np.abs(a[..., 2])
    a[..., 3:] *= 10
    return a


REF_MAX_ENVS = 32


@functools.cache
def _settled(sc, B):
    """The B settled start states every row starts from (C reset, float64; once per scene and
    B; untimed, so on every core: one thread took over a minute for B = 16384 on a GPU host)."""
    sim = Simulator(sc, "c")
    s = sim.reset(_contexts(sc, B))
    sim.close()
    return s


def _loop_runner(sc, s, a):
    """A callable running the plain single-thread ``mj_step`` loop over the environments of
    state ``s`` (batched) with actions ``a (n, A, G, 6)``: the same per-step mocap targets as
    ``Simulator.rollout`` (computed here, outside the timed loop)."""
    m = sc.mj_model
    d = mujoco.MjData(m)
    n, A = a.shape[:2]
    K, gid = sc.steps_per_action, sc.gripper_mocap_ids
    plans = []  # per env: the (A*K, G, .) mocap targets
    for b in range(n):
        pos, quat, ps, qs = s.gripper_pos[b], s.gripper_quat[b], [], []
        for k in range(A):
            p, q = env.gripper_trajectory(pos, quat, a[b, k].astype(np.float64), K, xp=np)
            ps.append(p)
            qs.append(q)
            pos, quat = p[-1], q[-1]
        plans.append((np.concatenate(ps), np.concatenate(qs)))

    def run():
        nan = False
        for b in range(n):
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
        return n * A * K, nan

    return run


def bench_c_rows(sc, B, A, rounds=3):
    """The reference loop (first ``min(B, REF_MAX_ENVS)`` of the B environments) and
    ``Simulator(backend="c")`` with 1 and 2 threads, timed round-robin ``rounds`` times (best of
    each), so that load changes on the shared machine hit all three alike."""
    n = min(B, REF_MAX_ENVS)
    s, a = _settled(sc, B), _actions(sc, B, A)
    loop = _loop_runner(sc, jax.tree.map(lambda x: x[:n], s), a[:n])
    sims = {nt: Simulator(sc, "c", nthread=nt) for nt in (1, 2)}
    best = {"loop": 1e9, 1: 1e9, 2: 1e9}
    bad = dict.fromkeys(best, False)
    try:
        for _ in range(rounds):
            for k in best:
                t0 = time.perf_counter()
                if k == "loop":
                    _, nan = loop()
                else:
                    nan = bool(sims[k].rollout(s, a)[0].unstable.any())
                best[k] = min(best[k], time.perf_counter() - t0)
                bad[k] |= nan
    finally:
        for sim in sims.values():
            sim.close()
    K = sc.steps_per_action
    rows = [dict(backend="C mj_step loop", B=B, threads=1, ref_envs=n,
                 env_steps_per_s=n * A * K / best["loop"], nan=bad["loop"])]
    rows += [dict(backend=f"C rollout nthread={nt}", B=B, threads=nt,
                  env_steps_per_s=B * A * K / best[nt], nan=bad[nt]) for nt in (1, 2)]
    return rows


def _ceiling_worker(task, n, A, rank, barrier, queue):
    sc = build_scene(task)
    run = _loop_runner(sc, _settled(sc, n), _actions(sc, n, A))
    run()  # warm up
    solo = None
    for turn in range(barrier.parties):  # each process alone, in turn
        barrier.wait()
        if turn == rank:
            t0 = time.perf_counter()
            steps, _ = run()
            solo = steps / (time.perf_counter() - t0)
    barrier.wait()  # then all at once
    t0 = time.perf_counter()
    steps, nan = run()
    queue.put((steps / (time.perf_counter() - t0), solo, nan))


def bench_c_ceiling(task, B, A, procs=2):
    """The reference loop in ``procs`` processes: each alone in turn, then all at once. The row's
    throughput is the concurrent one per process; ``ceiling_per_core`` = concurrent / alone."""
    ctx = multiprocessing.get_context("spawn")
    barrier, queue = ctx.Barrier(procs), ctx.Queue()
    ps = [ctx.Process(target=_ceiling_worker, args=(task, B, A, i, barrier, queue))
          for i in range(procs)]
    for p in ps:
        p.start()
    res = [queue.get(timeout=900) for _ in ps]
    for p in ps:
        p.join()
    together, alone = float(np.mean([r[0] for r in res])), float(np.mean([r[1] for r in res]))
    return dict(backend=f"C mj_step loop, {procs} processes at once (per process)", B=B,
                threads=1, env_steps_per_s=together, alone_env_steps_per_s=alone,
                ceiling_per_core=together / alone, nan=any(r[2] for r in res))


def bench_mjx(sc, B, A, label="MJX jit(vmap(scan))", mesh=None):
    """MJX rollout from the settled start states (float32); ``mesh``: sharded over devices."""
    s = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32 if x.dtype.kind == "f" else None),
                     _settled(sc, B))
    a = jnp.asarray(_actions(sc, B, A))
    if mesh is None:
        f = env.compiled(sc, "rollout", True)
        t0 = time.perf_counter()
        fc = f.lower(s, a).compile()
        comp = time.perf_counter() - t0
    else:
        t0 = time.perf_counter()
        jax.block_until_ready(parallel.sharded_rollout(sc, s, a, mesh)[0].qpos)
        comp = time.perf_counter() - t0  # compile + one run
        fc = lambda s, a: parallel.sharded_rollout(sc, s, a, mesh)  # noqa: E731
    times = []
    for _ in range(2 if B <= 32 else 1):
        t0 = time.perf_counter()
        s2, _ = fc(s, a)
        jax.block_until_ready(s2.qpos)
        times.append(time.perf_counter() - t0)
    n = B * A * sc.steps_per_action
    return dict(backend=label, B=B, threads=None, env_steps_per_s=n / min(times),
                compile_s=comp, nan=bool(np.asarray(s2.unstable).any()),
                device=str(jax.devices()[0].platform),
                devices=1 if mesh is None else mesh.size)


def _variant_scene(task, **phys):
    base = build_scene(task).cfg
    return build_scene(task, dataclasses.replace(
        base, physics=dataclasses.replace(base.physics, **phys)))


def run(args, on_row=lambda rows: None):
    """All measurements; ``on_row(rows)`` is called after each one (incremental results)."""
    rows = []
    batches = [2] if args.quick else [1, 8, 32, 128]
    if args.gpu:
        batches += [1024, 4096]
    if args.batches:
        batches = args.batches
    A = 1 if args.quick else 2
    ndev = len(jax.devices())
    mesh = parallel.make_mesh() if ndev > 1 and jax.devices()[0].platform == "cpu" else None

    def add(row):
        rows.append(row)
        print(row, flush=True)
        on_row(rows)

    for task in args.tasks:
        sc = build_scene(task)
        info = dict(task=task, nv=sc.mj_model.nv, ntendon=sc.mj_model.ntendon,
                    neq=sc.mj_model.neq, particles=sc.num_particles)
        print("scene", info, flush=True)
        for B in batches:
            if "c" in args.backends and B <= 1024:
                for row in bench_c_rows(sc, B, A):
                    add({**info, **row})
            if "mjx" in args.backends:
                add({**info, **bench_mjx(sc, B, A)})
                if mesh is not None and B >= ndev:
                    add({**info, **bench_mjx(sc, B, A, f"MJX shard_map over {ndev} CPU devices",
                                             mesh=mesh)})
        if "c" in args.backends and args.ceiling and not args.quick:
            add({**info, **bench_c_ceiling(task, REF_MAX_ENVS, A)})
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
            add({**info, **bench_mjx(_variant_scene(task, **kw), args.variant_batch, A,
                                     f"MJX variant: {name}")})
        stock = build_scene(task)  # a fresh Scene: its own compile cache
        real = env.physics_step
        env.physics_step = lambda scene, stock=stock, real=real: (
            mjx.step if scene is stock else real(scene))
        try:
            add({**info, **bench_mjx(stock, args.variant_batch, A, "MJX variant: stock mjx.step")})
        finally:
            env.physics_step = real
        for name, bit in (("contacts disabled", dis.mjDSBL_CONTACT),
                          ("equality disabled", dis.mjDSBL_EQUALITY)):
            vs = build_scene(task)
            vs.mj_model.opt.disableflags |= int(bit)  # profiling only: changes physics
            add({**info, **bench_mjx(vs, args.variant_batch, A, f"MJX variant: {name}")})
    return rows


def _ratios(rows):
    out = []
    for task in sorted({r["task"] for r in rows}):
        rs = [r for r in rows if r["task"] == task]
        def by(name, rs=rs):
            return {r["B"]: r["env_steps_per_s"] for r in rs if r["backend"].startswith(name)}

        c1, c2 = by("C rollout nthread=1"), by("C rollout nthread=2")
        ref = {r["B"]: r["env_steps_per_s"] for r in rs if r["backend"] == "C mj_step loop"}
        mj, mjs = by("MJX jit(vmap(scan))"), by("MJX shard_map")
        ceil = next((r for r in rs if r["backend"].endswith("(per process)")), None)
        for B in sorted(set(mj) | set(c2) | set(ref)):
            def q(x, rf=ref.get(B)):
                return (x / rf) if rf and x is not None else None

            out.append(dict(
                task=task, B=B, mjx_over_c1=q(mj.get(B)), mjx_sharded_over_c1=q(mjs.get(B)),
                c2_per_core_over_c1=q(c2[B] / 2) if B in c2 else None,
                c2_over_c1_rollout=(c2[B] / c1[B]) if B in c1 and B in c2 else None,
                ceiling_per_core=ceil["ceiling_per_core"] if ceil and ceil["B"] == B else None))
    return out


def _md(rows, ratios, meta):
    f = lambda x, d=0: "" if x is None else (f"{x:,.{d}f}")
    lines = ["# Simulator throughput", "",
             f"Run: `{meta['command']}` on {meta['host']} ({meta['cpus']} CPUs), "
             f"jax {meta['jax']} ({meta['device']}, {meta.get('device_kind', '?')}), "
             f"precision {meta.get('precision', '?')}, mujoco {meta['mujoco']}, {meta['date']}.",
             "", meta["note"] + f" Load average (1, 5, 15 min) at write: {meta['load_avg']}."
             + (" PARTIAL: the run was still going." if meta["partial"] else ""), "",
             "| task | backend | B | env-steps/s | compile s | NaN/unstable |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['task']} | {r['backend']} | {r['B']} | {f(r['env_steps_per_s'])} | "
                     f"{f(r.get('compile_s'), 1)} | {r['nan']} |")
    lines += ["", "Ratios against MuJoCo C single-thread (the `mj_step` loop at the same B, same "
              "model and environments). Ceiling per core: the reference loop in one of two "
              "processes running at once, over the same loop alone (its row): the most a "
              "2-thread path can reach per core on this machine.",
              "", "| task | B | MJX / C 1-thread | MJX sharded / C 1-thread | "
              "C 2-thread per core / C 1-thread | C rollout 2 / 1 threads | ceiling per core |",
              "|---|---|---|---|---|---|---|"]
    for r in ratios:
        lines.append(f"| {r['task']} | {r['B']} | {f(r['mjx_over_c1'], 3)} | "
                     f"{f(r['mjx_sharded_over_c1'], 3)} | {f(r['c2_per_core_over_c1'], 2)} | "
                     f"{f(r['c2_over_c1_rollout'], 2)} | {f(r['ceiling_per_core'], 2)} |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true",
                   help="smoke run: packaging only, B = 2, one action, no sharded, variant or "
                   "ceiling rows (tests the script, measures nothing)")
    p.add_argument("--gpu", action="store_true", help="add MJX rows at B = 1024, 4096")
    p.add_argument("--tasks", nargs="+", default=None,
                   help="scenes (default: retraction packaging; --quick: packaging)")
    p.add_argument("--backends", nargs="+", default=["c", "mjx"])
    p.add_argument("--batches", nargs="+", type=int, help="override the batch sizes")
    p.add_argument("--variant-batch", type=int, default=32, help="B of the MJX variant rows")
    p.add_argument("--variant-tasks", nargs="+", default=["retraction"],
                   help="tasks that get the MJX variant rows")
    p.add_argument("--no-variants", dest="variants", action="store_false")
    p.add_argument("--no-ceiling", dest="ceiling", action="store_false",
                   help="skip the two-process C ceiling row")
    p.add_argument("--cpu-devices", type=int, default=None,
                   help="XLA host devices for the sharded MJX row (CPU only; 1: no such row; "
                   "default: os.cpu_count(), --quick: 1)")
    p.add_argument("--out", default=os.path.join(HERE, "results", "sim_throughput"))
    p.add_argument("--note", default="The 2-core CPU was shared with other jobs during this "
                   "run: numbers are noisy lower bounds.")
    args = p.parse_args(argv)
    if args.tasks is None:
        args.tasks = ["packaging"] if args.quick else ["retraction", "packaging"]
    if args.cpu_devices is None:
        args.cpu_devices = 1 if args.quick else (os.cpu_count() or 1)
    if args.cpu_devices < 1:
        p.error("--cpu-devices must be >= 1")
    if not args.gpu:
        jax.config.update("jax_num_cpu_devices", args.cpu_devices)  # before JAX starts
    rows = run(args, on_row=lambda rows: _write(args, rows, partial=True))
    print(_write(args, rows, partial=False))


def _write(args, rows, partial):
    ratios = _ratios(rows)
    meta = dict(command="python bench/sim_throughput.py " + " ".join(
        a for a in os.sys.argv[1:]), host=platform.node(), cpus=os.cpu_count(),
        jax=jax.__version__, device=str(jax.devices()[0]),
        device_kind=jax.devices()[0].device_kind,
        precision=("float64" if jax.config.jax_enable_x64 else "float32") + " (MJX; C float64)",
        mujoco=mujoco.__version__,
        date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), note=args.note,
        load_avg=os.getloadavg(), partial=partial)
    md = _md(rows, ratios, meta)
    write_json(args.out + ".json", dict(meta=meta, rows=rows, ratios=ratios))
    write_text(args.out + ".md", md)
    return md


if __name__ == "__main__":
    main()
