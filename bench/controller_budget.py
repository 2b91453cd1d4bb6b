"""The controller's ceiling against its training cost: DeformerNet variants servoed to the
demonstrated goals of one split.

Usage: python bench/controller_budget.py --task retraction
       --variant NAME='BINDING; BINDING' [--variant ...] [--split validation] [--contexts 100]
       [--preset cpu] [--workdir runs] [--out bench/results] [--name controller_budget_TASK]
       [--quick]

Each variant is the task's ``TASK_10demos`` experiment composed with its gin bindings (e.g.
``controller.num_samples = 4000; controller.steps = 2000`` or
``diffdef_jax.data.controller.ControllerDataConfig.hindsight = True``). Its controller stage
runs through the pipeline (``run_experiment(..., until='controller')``: cached under
``runs/controllers/`` by its key, so a variant that was built before is reused) and the
trained DeformerNet is servoed on MuJoCo C, from the first ``--contexts`` contexts of
``--split``, to the goals of ``eval.ceiling.goal_clouds``: ``demonstrated`` (one mode per
context, drawn from its key, the pipeline's ``ceiling`` row), each demonstrated mode's goal
(``modeK``) and the camera view of the particle-wise average of the demonstrated goal states
(``average``, observed with ``key(7)``). A row per
variant and goal: success (task share >= the task's line, no tool contact), median share, tool
contact, the final cloud's Chamfer to its goal, where the first plan took the grasped
particles against the demonstration (``first_plan_summary``), and the controller's cost
(records, steps, batch, the stage's wall time, training steps/s). Writes ``NAME.{json,md}`` and
``NAME_trials.npz`` (per trial, keyed ``VARIANT/GOAL/FIELD``). ``--quick`` (a smoke run
of this script, measures nothing): the ``tiny`` preset, 2 contexts, the demonstrated
goal only, the variant ``quick=`` (the defaults) when none is given, ``NAME_quick``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import jax
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "src"))

from diffdef_jax import config as config_lib  # noqa: E402
from diffdef_jax import experiment  # noqa: E402
from diffdef_jax.atomic import atomic_open, write_json, write_text  # noqa: E402
from diffdef_jax.data import store  # noqa: E402
from diffdef_jax.eval import ceiling  # noqa: E402
from diffdef_jax.eval import servo as S  # noqa: E402
from diffdef_jax.sampling import load_model  # noqa: E402
from diffdef_jax.sim import tasks  # noqa: E402
from diffdef_jax.sim.backends import Simulator  # noqa: E402

MM2 = 1e6


def parse_variant(text: str) -> tuple[str, list[str]]:
    name, sep, bindings = text.partition("=")
    if not sep or not name.strip():
        raise SystemExit(f"--variant {text!r}: expected NAME='BINDING; BINDING' (NAME= for none)")
    return name.strip(), [b.strip() for b in bindings.split(";") if b.strip()]


def train_rate(ckpt: Path) -> float | None:
    """Median training steps/s of a controller workdir's metric log."""
    f = ckpt / "metrics.jsonl"
    if not f.is_file():
        return None
    rates = [json.loads(x).get("steps_per_s") for x in f.read_text().splitlines() if x.strip()]
    rates = [r for r in rates if r]
    return float(np.median(rates)) if rates else None


def first_plan_moves(scene, test: dict, mode, r: dict) -> dict:
    """Per trial, the grasped particles' move in the first plan (``first_plan_grasp_move``,
    (C, G, 3) m, from the servo's particles) and their move in the demonstration of the goal
    servoed to (``demonstrated_grasp_move``: to the mode's final particles; mode -1, the
    average: to the modes' mean)."""
    g = np.asarray(scene.grasp_particles)
    p = np.asarray(r["particles"])  # (C, T, P, 3): the state at the start of each plan
    after = p[:, 1] if p.shape[1] > 1 else np.asarray(r["final_particles"])
    start = np.asarray(test["start_particles"])[:, g]
    gp = np.asarray(test["goal_particles"])[:, :, g]  # (C, K, G, 3)
    m = np.asarray(mode)
    target = np.where((m >= 0)[:, None, None], gp[np.arange(len(m)), np.maximum(m, 0)],
                      gp.mean(1))
    return {"first_plan_grasp_move": (after[:, g] - p[:, 0, g]).astype(np.float32),
            "demonstrated_grasp_move": (target - start).astype(np.float32)}


def first_plan_summary(trial: dict, contact0) -> dict:
    """Medians over trials and grippers: the first plan's grasp move as a share of the
    demonstrated one (``first_plan_reach``), its height minus the demonstration's (mm), and
    that height difference over the trials touching the tool in the first plan."""
    mv, dm = trial["first_plan_grasp_move"], trial["demonstrated_grasp_move"]
    reach = np.linalg.norm(mv, axis=-1) / np.maximum(np.linalg.norm(dm, axis=-1), 1e-9)
    dz = 1e3 * (mv[..., 2] - dm[..., 2])
    hit = np.asarray(contact0, bool)
    return {"first_plan_reach_median": float(np.median(reach)),
            "first_plan_dz_mm_median": float(np.median(dz)),
            "first_plan_dz_mm_contact_median": float(np.median(dz[hit])) if hit.any() else None,
            "first_plan_contact_pct": 100.0 * float(hit.mean())}


def servo_rows(task: str, ctrl, test: dict, goals_of: list[str],
               trials: dict | None = None) -> list[dict]:
    """Servo ``ctrl`` from the contexts of ``test`` to each goal kind, under the current gin
    configuration's ``ServoConfig``. ``trials`` (a dict) receives each kind's per-trial arrays:
    context ids, final task share, tool contact, final-to-goal Chamfer (m²), plans, the goal
    and the final cloud."""
    trials = {} if trials is None else trials
    cfg = S.ServoConfig()
    scene = S.task_scene(task)
    T = tasks.get(task)
    sim = Simulator(scene, "c")
    rows = []
    try:
        start = sim.reset(T.context_from_vector(test["context_params"]))
        for kind in goals_of:
            goals, mode = ceiling.goal_clouds(
                T, kind, test, seed=0, key=jax.random.key(7) if kind == "average" else None)
            t0 = time.perf_counter()
            r = S.servo(scene, ctrl, start, goals, jax.random.key(1), cfg, backend="c",
                        sim=sim)
            f = np.asarray(r["final_task_fraction"], np.float64)
            free = ~np.asarray(r["any_contact"], bool)
            fc = np.asarray(r["final_chamfer"], np.float64)
            trials[kind] = dict(
                context_id=np.asarray(test["context_id"]), final_task_fraction=f,
                any_contact=~free, final_goal_chamfer=fc,
                num_plans=np.asarray(r["num_plans"]), goal=np.asarray(goals, np.float32),
                final_cloud=np.asarray(r["final_cloud"], np.float32),
                **first_plan_moves(scene, test, mode, r))
            fp = first_plan_summary(trials[kind], np.asarray(r["tool_contact"])[:, 0])
            rows.append(dict(
                goal=kind, contexts=len(f), servo_stop_translation=float(cfg.stop_translation),
                servo_substeps=int(cfg.substeps),
                servo_settle_actions=int(cfg.settle_actions),
                mean_plans=float(r["num_plans"].mean()),
                unstable=int(np.asarray(r["unstable"]).sum()),
                success_pct=100.0 * float(((f >= T.success_fraction) & free).mean()),
                median_task_pct=100.0 * float(np.median(f)),
                contact_pct=100.0 * float((~free).mean()),
                initial_chamfer_median=float(np.median(r["initial_chamfer"])),
                final_goal_chamfer_median=float(np.median(fc)),
                final_goal_chamfer_quartiles=[float(q) for q in np.quantile(fc, [0.25, 0.75])],
                per_plan_median_chamfer=[float(v) for v in np.median(r["chamfer"], 0)],
                per_plan_contact_pct=[round(100.0 * float(v), 1)
                                      for v in np.asarray(r["tool_contact"]).mean(0)],
                **fp, seconds=round(time.perf_counter() - t0, 1)))
            print(rows[-1], flush=True)
    finally:
        sim.close()
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", required=True, choices=tasks.names())
    ap.add_argument("--variant", action="append", default=[],
                    help="NAME='gin binding; gin binding' (repeatable; NAME= for the defaults)")
    ap.add_argument("--merge", nargs="+", default=None, metavar="JSON",
                    help="run nothing: combine the rows of earlier runs' JSON files into NAME")
    ap.add_argument("--split", default="validation", choices=["validation", "test"])
    ap.add_argument("--contexts", type=int, default=100)
    ap.add_argument("--goals", nargs="+", default=None,
                    help="goal kinds (default: every mode, then average)")
    ap.add_argument("--preset", default=config_lib.DEFAULT_PRESET)
    ap.add_argument("--workdir", default="runs")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results"))
    ap.add_argument("--name", default=None)
    ap.add_argument("--quick", action="store_true",
                    help="smoke run: tiny preset, 2 contexts, demonstrated goal, NAME_quick")
    args = ap.parse_args(argv)
    if args.quick:
        args.preset, args.contexts = "tiny", min(args.contexts, 2)
        args.goals = args.goals or ["demonstrated"]
        if not args.merge and not args.variant:
            args.variant = ["quick="]
    if bool(args.merge) == bool(args.variant):
        ap.error("give --variant (repeatable) or --merge, not both")
    variants = [parse_variant(v) for v in args.variant]
    exp = f"{args.task}_10demos"
    out = Path(args.out)
    name = (args.name or f"controller_budget_{args.task}") + ("_quick" if args.quick else "")
    rows, t_all, per_trial = [], time.perf_counter(), {}
    if args.merge:
        for f in args.merge:
            doc = json.loads(Path(f).read_text())
            if doc["task"] != args.task or doc["split"] != args.split:
                raise SystemExit(f"{f}: task/split {doc['task']}/{doc['split']} != "
                                 f"{args.task}/{args.split}")
            for r in doc["rows"]:  # rows written before these fields: read their bindings
                bound = {b.split("=")[0].strip().rsplit(".", 1)[-1]: b.split("=", 1)[1].strip()
                         for b in r["bindings"] if "ServoConfig." in b}
                r.setdefault("servo_stop_translation", float(bound.get(
                    "stop_translation", S.ServoConfig().stop_translation)))
                r.setdefault("servo_substeps", int(bound.get("substeps", 1)))
                r.setdefault("servo_settle_actions", int(bound.get("settle_actions", 0)))
                r.setdefault("source", Path(f).name)
                rows.append(r)
        write_json(out / f"{name}.json", _doc(args, rows, t_all) | {"merged": args.merge})
        write_text(out / f"{name}.md", _table(args, rows))
        return 0
    for vname, bindings in variants:
        res = experiment.run_experiment(exp, args.preset, bindings, args.workdir,
                                        name=f"controller_budget-{vname}", until="controller",
                                        log=lambda s: None)
        plan = experiment.make_plan(config_lib.compose(exp, args.preset, bindings),
                                    args.workdir, f"controller_budget-{vname}")
        cdir = plan.stages["controller"].directory
        summ = res["controller"].summary or {}
        test, _ = store.read_dataset(plan.stages["test_set"].directory / args.split)
        c = min(args.contexts, len(test["current"]))
        test = {k: v[:c] for k, v in test.items()}
        modes = [f"mode{k}" for k in range(test["goals"].shape[1])]
        kinds = args.goals or ["demonstrated", *modes, "average"]
        ctrl = load_model(cdir / "ckpt")
        cset, st = plan.settings["controller"], res["controller"]
        trials: dict = {}
        for r in servo_rows(args.task, ctrl, test, kinds, trials):
            rows.append(dict(variant=vname, bindings=bindings, controller=str(cdir),
                             controller_key=plan.stages["controller"].key,
                             records=int(summ.get("num_samples", 0)),
                             steps=int(summ.get("steps", 0)), batch_size=int(cset.batch_size),
                             stage_seconds=None if st.reused else round(st.seconds, 1),
                             reused=bool(st.reused),
                             train_steps_per_s=train_rate(cdir / "ckpt"), **r))
        per_trial.update({f"{vname}/{kind}/{k}": v for kind, d in trials.items()
                          for k, v in d.items()})
        with atomic_open(out / f"{name}_trials.npz") as fh:
            np.savez_compressed(fh, **per_trial)
        write_json(out / f"{name}.json", _doc(args, rows, t_all))  # partial results survive
    write_json(out / f"{name}.json", _doc(args, rows, t_all))
    write_text(out / f"{name}.md", _table(args, rows))
    return 0


def _doc(args, rows, t0) -> dict:
    return {"task": args.task, "split": args.split, "preset": args.preset,
            "command": "python bench/controller_budget.py " + " ".join(sys.argv[1:]),
            "contexts": args.contexts, "machine": f"{platform.processor() or platform.machine()}"
            f", {os.cpu_count()} CPUs", "load_average_end": list(os.getloadavg()),
            "seconds": round(time.perf_counter() - t0, 1), "rows": rows}


def _first_plan_cell(r: dict) -> str:
    """The first plan's reach, height error, contact share and the contact trials' height
    error (blank for rows of runs that did not record them)."""
    if r.get("first_plan_reach_median") is None:
        return ""
    hit = r["first_plan_dz_mm_contact_median"]
    return (f"{100 * r['first_plan_reach_median']:.0f} %, {r['first_plan_dz_mm_median']:+.1f}, "
            f"{r['first_plan_contact_pct']:.0f} %, " + ("-" if hit is None else f"{hit:+.1f}"))


def _table(args, rows) -> str:
    cmd = "python bench/controller_budget.py " + " ".join(
        a if " " not in a else repr(a) for a in sys.argv[1:])
    run = f"Run: `{cmd}`"
    if args.merge:  # the rounds' own commands are listed with the study in results/README.md
        run += " (the rows of the earlier runs " + ", ".join(
            f"`{Path(f).name}`" for f in args.merge) + "; a row's `source` names its run)"
    lines = [f"# Controller budget: {args.task} ({args.split}, {args.contexts} contexts)", "",
             f"{run}. Each variant's DeformerNet servoed on MuJoCo C to the demonstrated "
             "goals (`demonstrated`: one mode per context drawn from its key, as the pipeline's "
             "ceiling row; `modeK`: mode K in every context) and to the camera view of the "
             "particle-wise average of the demonstrated goal states (`average`). Success: task "
             "share >= the success line and no tool contact. Final Chamfer: the final cloud to "
             "the goal it servoed to (mm², "
             "median [IQR]). Plan 0: the grasped particles' move in the first plan as a share "
             "of their move in the demonstration, its height minus the demonstration's (mm), "
             "the share of trials touching the tool in it, and their height difference "
             "(medians; `first_plan_summary`). Servo: sub-actions + settle actions per "
             "plan. Run: the study run a row came from (its JSON and trials file). Stage: the "
             "controller stage's wall time (data + training; blank "
             f"when reused). Load average at the end: {os.getloadavg()[0]:.1f} on "
             f"{os.cpu_count()} CPUs.", "",
             "| run | variant | records | steps | stage (s) | steps/s | stop (mm) | servo | goal | "
             "success | median share | tool contact | plans | final Chamfer (mm²) | "
             "plan 0: reach, dz (mm), contact, dz if contact |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    prefix = f"controller_budget_{args.task}_"
    for r in rows:
        run = Path(r.get("source", args.name or f"controller_budget_{args.task}")).stem
        run = run.removeprefix(prefix)
        q = r["final_goal_chamfer_quartiles"]
        sec = "" if r["stage_seconds"] is None else f"{r['stage_seconds']:.0f}"
        rate = "" if r["train_steps_per_s"] is None else f"{r['train_steps_per_s']:.2f}"
        lines.append(
            f"| {run} | {r['variant']} | {r['records']} | {r['steps']} | {sec} | {rate} | "
            f"{r['servo_stop_translation'] * 1e3:g} | "
            f"{r['servo_substeps']}+{r['servo_settle_actions']} | {r['goal']} | "
            f"{r['success_pct']:.0f} % | {r['median_task_pct']:.1f} % | {r['contact_pct']:.0f} % "
            f"| {r['mean_plans']:.2f} | {r['final_goal_chamfer_median'] * MM2:.1f} "
            f"[{q[0] * MM2:.1f}, {q[1] * MM2:.1f}] | {_first_plan_cell(r)} |")
    lines += ["", "Bindings:", ""]
    seen = set()
    for r in rows:
        if r["variant"] not in seen:
            seen.add(r["variant"])
            lines.append(f"- `{r['variant']}`: `{'; '.join(r['bindings']) or '(defaults)'}`")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
