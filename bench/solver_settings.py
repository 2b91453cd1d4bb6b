"""Solver iterations vs accuracy and speed: why ``PhysicsConfig`` uses CG 10 / line search 4.

    python bench/solver_settings.py [--quick] [--tasks retraction packaging]

For each setting (CG iterations / line-search iterations) and task: the same 32 contexts and 4
random gripper actions are run on MuJoCo C (float64, 2 threads) and the largest / median particle
deviation from a tightly converged reference (50 / 50) is recorded, with the peak joint speed (a
diverging setting shows up here); then MJX (``jit(vmap(scan))``, B = 32) and MuJoCo C single-thread
are timed on the same model in the same run, so the MJX / C ratio of each setting is comparable
across settings. Writes bench/results/solver_settings.{json,md}.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import sim_throughput as st  # noqa: E402
from diffdef_jax.atomic import write_json, write_text  # noqa: E402
from diffdef_jax.sim.backends import Simulator  # noqa: E402

SETTINGS = [(50, 50), (10, 10), (10, 4), (10, 2), (5, 4)]


def run(tasks, B, A, timed=True):
    rows = []
    for task in tasks:
        ref = None
        for it, ls in SETTINGS:
            sc = st._variant_scene(task, iterations=it, ls_iterations=ls)
            sim = Simulator(sc, "c", nthread=2)
            s = sim.reset(st._contexts(sc, B))
            _, out = sim.rollout(s, st._actions(sc, B, A))
            sim.close()
            p = np.concatenate([s.particles[:, None], out.particles], 1)
            ref = p if ref is None else ref
            dev = np.linalg.norm(p - ref, axis=-1)
            row = dict(task=task, iterations=it, ls_iterations=ls,
                       max_dev_mm=float(1e3 * np.nanmax(dev)),
                       median_dev_mm=float(1e3 * np.nanmedian(dev)),
                       peak_speed=float(np.max(out.peak_speed)),
                       unstable=bool(np.any(out.unstable)))
            if timed and (it, ls) != (50, 50):
                row["mjx_steps_per_s"] = st.bench_mjx(sc, B, A)["env_steps_per_s"]
                row["c1_steps_per_s"] = st.bench_c(sc, B, A, 1)["env_steps_per_s"]
                row["mjx_over_c1"] = row["mjx_steps_per_s"] / row["c1_steps_per_s"]
            rows.append(row)
            print(row, flush=True)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="8 contexts, 2 actions, no timing")
    ap.add_argument("--tasks", nargs="+", default=["retraction", "packaging"])
    ap.add_argument("--out", default=os.path.join(st.HERE, "results", "solver_settings"))
    args = ap.parse_args(argv)
    B, A = (8, 2) if args.quick else (32, 4)
    rows = run(args.tasks, B, A, timed=not args.quick)
    meta = dict(command="python bench/solver_settings.py " + " ".join(argv or sys.argv[1:]),
                host=platform.node(), cpus=os.cpu_count(), device=str(jax.devices()[0]),
                date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
                load_avg=os.getloadavg(), B=B, A=A)
    write_json(args.out + ".json", dict(meta=meta, rows=rows))
    f = lambda r, k, d: "" if r.get(k) is None else f"{r[k]:,.{d}f}"
    lines = ["# Solver settings: accuracy and speed", "",
             f"Run: `{meta['command']}` on {meta['host']} ({meta['cpus']} CPUs, {meta['device']}),"
             f" {meta['date']}, load average {tuple(round(x, 2) for x in meta['load_avg'])}. "
             f"{B} contexts x {A} random gripper actions; deviation = particle distance to the "
             "CG 50 / line search 50 trajectory on MuJoCo C (float64).", "",
             "| task | CG iterations | line-search iterations | max dev (mm) | median dev (mm) "
             "| peak speed (m/s) | MJX steps/s | C 1-thread steps/s | MJX / C |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['task']} | {r['iterations']} | {r['ls_iterations']} | "
                     f"{f(r, 'max_dev_mm', 3)} | {f(r, 'median_dev_mm', 4)} | "
                     f"{f(r, 'peak_speed', 3)} | {f(r, 'mjx_steps_per_s', 0)} | "
                     f"{f(r, 'c1_steps_per_s', 0)} | {f(r, 'mjx_over_c1', 3)} |")
    write_text(args.out + ".md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
