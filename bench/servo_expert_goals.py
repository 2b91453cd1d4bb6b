"""The controller's ceiling: servo an experiment's trained DeformerNet to the EXPERT goals.

Usage: python bench/servo_expert_goals.py --exp retraction_10demos [--preset cpu]
       [--contexts 60] [--stops 0.003] [--goals mode0 mode1 average demonstrated]
       [--split test] [--workdir runs] [--out bench/results] [--stem NAME]

The experiment's controller and test set must exist (run ``diffdef experiment --exp EXP
--until controller`` first). For each servo stop threshold (``ServoConfig.stop_translation``,
metres) and each goal kind, the first ``--contexts`` contexts of ``--split`` are servoed, on
MuJoCo C, to:

* ``modeK``: the demonstrated (ground-truth) goal cloud of mode K;
* ``demonstrated``: each context's demonstrated goal of the mode drawn from its key (the
  pipeline's ``ceiling`` stage's ``demonstrated`` row);
* ``average``: the cloud the task camera sees of the particle-wise average of the demonstrated
  goal states (``goal_particles`` averaged over modes, then observed like any state): what a goal
  model that averages the modes predicts at best (observed here with ``jax.random.key(7)``; the
  ``ceiling`` stage's ``demonstrated_average`` row observes each context with its own key).

The goal clouds come from the library (``diffdef_jax.eval.ceiling.goal_clouds``); this script
adds the sweep over stop thresholds. Every report of the pipeline carries the ceiling at the
configured threshold (the ``ceiling`` stage, ``runs/ceilings/``).

The closed-loop task share reached on the demonstrated goals bounds what any goal model can get
through this controller; the final Chamfer to the goal says whether the controller gets there;
the average's tool contact says whether this controller turns an averaged goal into a collision
(the claim the learned pipeline must show). Writes ``STEM.{json,md}`` (default
``servo_expert_goals_<task>``).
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
from diffdef_jax.eval import ceiling  # noqa: E402
from diffdef_jax.eval import servo as S  # noqa: E402
from diffdef_jax.sampling import load_model  # noqa: E402
from diffdef_jax.sim import tasks  # noqa: E402
from diffdef_jax.sim.backends import Simulator  # noqa: E402


def goal_clouds(task: str, kind: str, data: dict, seed: int) -> np.ndarray:
    """(B, N, 3) goal clouds of ``kind`` (``modeK``, ``demonstrated`` or ``average``, see the
    module docstring; ``diffdef_jax.eval.ceiling.goal_clouds``)."""
    key = jax.random.key(7) if kind == "average" else None
    try:
        return ceiling.goal_clouds(task, kind, data, seed=seed, key=key)[0]
    except ValueError as e:
        raise SystemExit(f"--goals {kind}: {e}") from None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--exp", required=True)
    ap.add_argument("--preset", default=config_lib.DEFAULT_PRESET)
    ap.add_argument("--contexts", type=int, default=60)
    ap.add_argument("--stops", type=float, nargs="+", default=[S.ServoConfig().stop_translation])
    ap.add_argument("--goals", nargs="+", default=["mode0", "mode1", "average"])
    ap.add_argument("--split", default="test", choices=["test", "validation"])
    ap.add_argument("--workdir", default="runs")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results"))
    ap.add_argument("--stem", default=None)
    ap.add_argument("--gin_binding", action="append", default=[], help="extra gin bindings")
    args = ap.parse_args(argv)
    plan = experiment.make_plan(config_lib.compose(args.exp, args.preset, args.gin_binding),
                                args.workdir, None)
    task = plan.settings["experiment"].task
    ctrl_dir = plan.stages["controller"].directory / "ckpt"
    test_dir = plan.stages["test_set"].directory / args.split
    for what, d in (("controller", ctrl_dir), (f"{args.split} set", test_dir)):
        if not d.exists():
            raise SystemExit(f"no {what} at {d}: run `diffdef experiment --exp {args.exp} "
                             f"--preset {args.preset} --until controller` first")
    test, _ = store.read_dataset(test_dir)
    c = min(args.contexts, len(test["current"]))
    test = {k: v[:c] for k, v in test.items()}
    ctrl = load_model(ctrl_dir)
    scene = S.task_scene(task)
    T = tasks.get(task)
    sim = Simulator(scene, "c")
    rows = []
    t_all = time.perf_counter()
    try:
        start = sim.reset(T.context_from_vector(test["context_params"]))
        for kind in args.goals:
            goals = goal_clouds(task, kind, test, plan.settings["experiment"].seed)
            for stop in args.stops:
                cfg = dataclasses.replace(S.ServoConfig(), stop_translation=float(stop))
                t0 = time.perf_counter()
                r = S.servo(scene, ctrl, start, goals, jax.random.key(1), cfg, backend="c",
                            sim=sim)
                f = np.asarray(r["final_task_fraction"], np.float64)
                free = ~np.asarray(r["any_contact"], bool)
                line = T.success_fraction
                rows.append(dict(
                    goal=kind, stop_translation_m=float(stop), contexts=int(c),
                    mean_plans=float(r["num_plans"].mean()),
                    unstable=int(np.asarray(r["unstable"]).sum()),
                    success_pct=100.0 * float(((f >= line) & free).mean()),
                    median_task_pct=100.0 * float(np.median(f)),
                    mean_task_pct=100.0 * float(f.mean()),
                    contact_pct=100.0 * float((~free).mean()),
                    initial_chamfer_median=float(np.median(r["initial_chamfer"])),
                    final_chamfer_median=float(np.median(r["final_chamfer"])),
                    final_chamfer_quartiles=[float(q) for q in
                                             np.quantile(r["final_chamfer"], [0.25, 0.75])],
                    per_plan_median_chamfer=[float(v) for v in np.median(r["chamfer"], 0)],
                    per_plan_median_task_pct=[round(100.0 * float(v), 1)
                                              for v in np.median(r["task_fraction"], 0)],
                    seconds=round(time.perf_counter() - t0, 1)))
                print(rows[-1], flush=True)
    finally:
        sim.close()
    out = Path(args.out)
    stem = args.stem or f"servo_expert_goals_{task}"
    res = {"experiment": args.exp, "preset": args.preset, "task": task, "split": args.split,
           "gin_bindings": args.gin_binding, "controller": str(ctrl_dir),
           "controller_key": plan.stages["controller"].key,
           "seconds": round(time.perf_counter() - t_all, 1), "rows": rows}
    write_json(out / f"{stem}.json", res)
    cmd = " ".join(["python bench/servo_expert_goals.py"] + (argv if argv is not None
                                                              else sys.argv[1:]))
    lines = [f"# Servo to expert goals: {task}", "",
             f"Run: `{cmd}` (MuJoCo C, the experiment's DeformerNet, {c} {args.split} "
             "contexts). Goals: `modeK` the demonstrated goal of mode K; `demonstrated` the "
             "demonstrated goal of the mode drawn from each context's key; `average` the camera "
             "cloud of the particle-wise average of the demonstrated goal states. Chamfer in "
             "mm² (final cloud to the goal it servoed to); success = share past the line and "
             "no tool contact.", "",
             "| goal | stop (mm) | plans | success | median share | tool contact | "
             "Chamfer start (mm²) | Chamfer final (mm², median [IQR]) |",
             "|---|---|---|---|---|---|---|---|"]
    mm2 = 1e6
    for r in rows:
        q = r["final_chamfer_quartiles"]
        lines.append(f"| {r['goal']} | {r['stop_translation_m'] * 1e3:g} | "
                     f"{r['mean_plans']:.2f} | {r['success_pct']:.0f} % | "
                     f"{r['median_task_pct']:.1f} % | {r['contact_pct']:.0f} % | "
                     f"{r['initial_chamfer_median'] * mm2:.0f} | "
                     f"{r['final_chamfer_median'] * mm2:.0f} [{q[0] * mm2:.0f}, "
                     f"{q[1] * mm2:.0f}] |")
    write_text(out / f"{stem}.md", "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
