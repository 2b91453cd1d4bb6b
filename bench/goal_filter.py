"""Sample-and-filter on a finished run: the servoed goal the first draw, or the first draw the
task's geometric check passes at each margin, closed loop on the run's own split.

Usage: python bench/goal_filter.py --run W/RUN [--exp EXP] [--margins 0.002 0.004] [--threshold 1.0]
       [--controller W/controllers/TASK-KEY] [--contexts 100] [--out bench/results]
       [--name STEM]

Reads the run's ``plan.json`` (its experiment, preset and bindings, composed with this code's
configs, give the evaluation settings; its stage directories give the trained goal model, the
controller and the contexts, so a run whose stages ran at an older commit is read as it is),
draws the goals as the evaluation does (``eval.goals.draw_goals`` from
``eval.goals.sampling_key``, the same batches) and servoes, for each variant, every context's
servoed draw (``eval.goals.servoed_first`` and ``eval.goals.score_goals``): ``first draw`` (the
pipeline's default; with the run's own controller it must reproduce the run's
``eval/results.npz``, and the table says whether it does) and ``filter, margin M mm``
(``evaluation.goal_filter = True`` at that margin; ``eval.goal_filter``). ``--controller``
servoes with another controller stage's DeformerNet (its ``ckpt``) instead of the run's.
Writes ``STEM.json`` (each variant's ``report.summarize`` metrics, the filter's cost and the
per-trial picks and metrics) and ``STEM.md``. The split is the run's (``evaluation.split``):
choose margins on a validation run, then read a test run once.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "src"))

from diffdef_jax import config as config_lib  # noqa: E402
from diffdef_jax import experiment  # noqa: E402
from diffdef_jax.atomic import write_json, write_text  # noqa: E402
from diffdef_jax.data import store  # noqa: E402
from diffdef_jax.eval import goals, report  # noqa: E402
from diffdef_jax.models import registry  # noqa: E402
from diffdef_jax.models.diffdef_sampling import load_latent_prior  # noqa: E402
from diffdef_jax.sampling import load_model  # noqa: E402
from diffdef_jax.sim import tasks  # noqa: E402

MM2 = 1e6
PER_TRIAL = ("task_fraction", "tool_contact", "goal_chamfer", "final_chamfer", "num_plans",
             "unstable")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True, help="a finished run directory W/EXP (plan.json)")
    ap.add_argument("--margins", nargs="+", type=float, default=None,
                    help="goal-check margins (m); default: the task's goal_check_margin")
    ap.add_argument("--exp", default=None,
                    help="the run's experiment (default: plan.json's, which is the run's name "
                    "for a run made with --name)")
    ap.add_argument("--threshold", type=float, default=1.0)
    ap.add_argument("--controller", default=None, help="another controller stage directory")
    ap.add_argument("--contexts", type=int, default=None, help="default: the run's")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results"))
    ap.add_argument("--name", default=None)
    args = ap.parse_args(argv)
    run = Path(args.run)
    plan_json = json.loads((run / "plan.json").read_text())
    dirs = {k: Path(v["dir"]) for k, v in plan_json["stages"].items()}
    exp = args.exp or plan_json["experiment"]
    resolved = config_lib.compose(exp, plan_json["preset"], plan_json["bindings"])
    plan = experiment.make_plan(resolved, run.parent, run.name)
    st, ev = plan.settings["experiment"], plan.settings["evaluation"]
    task, entry = tasks.get(st.task), registry.get(st.model)
    if not entry.generative:
        raise SystemExit(f"{run}: {st.model} draws one goal per context; nothing to filter")
    margins = args.margins or [task.goal_check_margin]
    test, _ = store.read_dataset(dirs["test_set"] / ev.split)
    c = min(args.contexts or ev.num_contexts, len(test["current"]))
    test = {k: v[:c] for k, v in test.items()}
    ckpt = dirs["goal_model"] / "ckpt"
    model = load_model(ckpt)
    prior = load_latent_prior(ckpt) if ev.latent_prior == "model" else None
    if ev.latent_prior == "aggregate":
        raise SystemExit("the aggregate latent bank is not supported here")
    ctrl_dir = Path(args.controller) if args.controller else dirs["controller"]
    controller = load_model(ctrl_dir / "ckpt")
    key = goals.sampling_key(st.seed)
    t0 = time.perf_counter()
    samples = goals.draw_goals(st.model, model, test["current"], test["context"], key,
                               num_samples=ev.num_samples, batch_size=ev.batch_size,
                               sampler=ev.sampler,
                               steps=ev.sampler_steps if ev.sampler == "ddim" else None,
                               z_scale=task.z_scale if ev.z_scale is None else ev.z_scale,
                               latent_prior=prior, log=print)
    sample_s = time.perf_counter() - t0
    cmd = "python bench/goal_filter.py " + " ".join(argv if argv is not None else sys.argv[1:])
    out: dict = {"command": cmd, "run": str(run), "task": st.task, "split": ev.split,
                 "contexts": int(c), "num_samples": int(samples.shape[1]),
                 "controller": str(ctrl_dir), "threshold": args.threshold,
                 "sampling_s": sample_s, "variants": []}
    variants = [("first draw", None)] + [(f"filter, margin {m * 1000:g} mm", m) for m in margins]
    for label, margin in variants:
        ordered, filtered = goals.servoed_first(task, samples, test["context"],
                                                goal_filter_on=margin is not None, margin=margin,
                                                threshold=args.threshold, log=print)
        t0 = time.perf_counter()
        res, _, _ = goals.score_goals(task, test, ordered, generative=True, controller=controller,
                                      key=key, max_plans=ev.max_plans or task.max_plans,
                                      backend=ev.backend, batch_size=ev.batch_size,
                                      filtered=filtered, log=print)
        summary = report.summarize(res, st.task, st.model)
        row = {"label": label, "margin": margin, "servo_s": time.perf_counter() - t0,
               "summary": summary,
               "per_trial": {k: np.asarray(res[k]).tolist() for k in PER_TRIAL if k in res}}
        if filtered is not None:
            row["per_trial"]["pick"] = filtered["pick"].tolist()
            row["per_trial"]["draws"] = filtered["draws"].tolist()
        else:
            own = dirs["evaluate"] / "results.npz"
            if own.is_file() and args.controller is None:
                with np.load(own) as z:
                    row["reproduces_run"] = bool(
                        np.array_equal(z["task_fraction"][:c], res["task_fraction"],
                                       equal_nan=True)
                        and np.array_equal(z["goal_chamfer"][:c], res["goal_chamfer"]))
        out["variants"].append(row)
        print({k: v for k, v in row.items() if k != "per_trial"}, flush=True)
        write_json(Path(args.out) / f"{args.name or 'goal_filter_' + st.task}.json", out)
    stem = args.name or f"goal_filter_{st.task}"

    def f(v, fmt):
        return "-" if v is None else format(v, fmt)

    md = [f"# Sample-and-filter: {exp} on its {ev.split} split", "",
          f"Command: `{cmd}`. The run's trained goal model ({samples.shape[1]} DDPM draws per "
          f"context, {c} contexts, the pipeline's keys), servoed with the controller at "
          f"`{ctrl_dir}`; threshold {args.threshold:g} (a draw passes when that share of its "
          f"points passes `Task.goal_check`). Sampling took {sample_s:.0f} s (all variants "
          "share the draws; the filter's cost is the draws a robot makes until one passes).",
          "", "| servoed goal | collision avoidance | median task share | success | goal "
          "Chamfer median (mm²) | final Chamfer median (mm²) | passed | draws per context | "
          "reproduces the run |", "|---|---|---|---|---|---|---|---|---|"]
    for row in out["variants"]:
        s = row["summary"]
        ca = s.get("collision_avoidance_pct")
        md.append(
            f"| {row['label']} | {f(ca, '.0f') + ' %' if ca is not None else '-'} | "
            f"{f(s.get('median_task_pct'), '.1f')} % | {f(s.get('success_pct'), '.0f')} % | "
            f"{s['goal_chamfer_median'] * MM2:.1f} | {s['final_chamfer_median'] * MM2:.1f} | "
            f"{f(s.get('goal_filter_passed_pct'), '.0f')} | "
            f"{f(s.get('goal_filter_draws_mean'), '.2f')} | "
            f"{ {True: 'yes', False: 'NO'}.get(row.get('reproduces_run'), '-') } |")
    write_text(Path(args.out) / f"{stem}.md", "\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
