"""The controller's ceiling: servo an experiment's trained DeformerNet to the EXPERT goals.

Usage: python bench/servo_expert_goals.py --exp retraction_10demos [--preset cpu]
       [--contexts 60] [--stops 0.006 0.003 0] [--workdir runs] [--out bench/results]

The experiment's controller and test set must exist (run ``diffdef experiment --exp EXP
--until controller`` first). For each servo stop threshold (``ServoConfig.stop_translation``,
metres) the first ``--contexts`` test contexts are servoed, on MuJoCo C, to their mode-0
ground-truth goal cloud: the closed-loop task share it reaches bounds what any goal model can
get through this controller. It separates "the goals are wrong" from "the controller cannot
reach right goals". Writes ``servo_expert_goals_<task>.{json,md}``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import jax
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "src"))

from diffdef_jax import config as config_lib  # noqa: E402
from diffdef_jax import experiment  # noqa: E402
from diffdef_jax.atomic import write_json, write_text  # noqa: E402
from diffdef_jax.data import store  # noqa: E402
from diffdef_jax.eval import servo as S  # noqa: E402
from diffdef_jax.sampling import load_model  # noqa: E402
from diffdef_jax.sim import tasks  # noqa: E402
from diffdef_jax.sim.backends import Simulator  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--exp", required=True)
    ap.add_argument("--preset", default=config_lib.DEFAULT_PRESET)
    ap.add_argument("--contexts", type=int, default=60)
    ap.add_argument("--stops", type=float, nargs="+", default=[0.006, 0.003, 0.0])
    ap.add_argument("--workdir", default="runs")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results"))
    args = ap.parse_args(argv)
    plan = experiment.make_plan(config_lib.compose(args.exp, args.preset, []), args.workdir, None)
    task = plan.settings["experiment"].task
    ctrl_dir = plan.stages["controller"].directory / "ckpt"
    test_dir = plan.stages["test_set"].directory / "test"
    for what, d in (("controller", ctrl_dir), ("test set", test_dir)):
        if not d.exists():
            raise SystemExit(f"no {what} at {d}: run `diffdef experiment --exp {args.exp} "
                             f"--preset {args.preset} --until controller` first")
    test, _ = store.read_dataset(test_dir)
    c = min(args.contexts, len(test["current"]))
    test = {k: v[:c] for k, v in test.items()}
    ctrl = load_model(ctrl_dir)
    scene = S.task_scene(task)
    sim = Simulator(scene, "c")
    rows = []
    try:
        start = sim.reset(tasks.get(task).context_from_vector(test["context_params"]))
        for stop in args.stops:
            cfg = dataclasses.replace(S.ServoConfig(), stop_translation=float(stop))
            t0 = time.perf_counter()
            r = S.servo(scene, ctrl, start, test["goals"][:, 0], jax.random.key(1), cfg,
                        backend="c", sim=sim)
            f = np.asarray(r["final_task_fraction"], np.float64)
            rows.append(dict(
                stop_translation_m=float(stop), contexts=int(c),
                mean_plans=float(r["num_plans"].mean()),
                success_pct=100.0 * float((f >= tasks.get(task).success_fraction).mean()),
                median_task_pct=100.0 * float(np.median(f)),
                mean_task_pct=100.0 * float(f.mean()),
                contact_pct=100.0 * float(r["any_contact"].mean()),
                per_plan_median_task_pct=[round(100.0 * float(v), 1)
                                          for v in np.median(r["task_fraction"], 0)],
                seconds=round(time.perf_counter() - t0, 1)))
            print(rows[-1], flush=True)
    finally:
        sim.close()
    out = Path(args.out)
    res = {"experiment": args.exp, "preset": args.preset, "task": task,
           "controller": str(ctrl_dir), "rows": rows}
    write_json(out / f"servo_expert_goals_{task}.json", res)
    share = "past the plane" if task == "retraction" else "inside the box"
    lines = [f"# Servo to expert goals: {task}", "",
             f"Run: `python bench/servo_expert_goals.py --exp {args.exp} --preset {args.preset} "
             f"--contexts {args.contexts} --stops {' '.join(map(str, args.stops))}` (MuJoCo C, "
             f"the experiment's DeformerNet, mode-0 expert goals, {c} test contexts).", "",
             f"| stop (mm) | plans | success (≥ 99 % {share}) | median share | mean share | "
             "tool contact |", "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['stop_translation_m'] * 1e3:g} | {r['mean_plans']:.2f} | "
                     f"{r['success_pct']:.0f} % | {r['median_task_pct']:.1f} % | "
                     f"{r['mean_task_pct']:.1f} % | {r['contact_pct']:.0f} % |")
    write_text(out / f"servo_expert_goals_{task}.md", "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
