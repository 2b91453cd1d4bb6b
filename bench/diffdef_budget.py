"""DiffDef training budgets on the 2-core CPU: cost (training wall time, steps/s) and goal
quality on the VALIDATION split, for a few configurations around the cpu preset.

Usage: python bench/diffdef_budget.py --train DIR --validation DIR [--rows NAME ...]
       [--seeds 0 1 ...] [--out bench/results] [--name STEM] [--contexts 100] [--smoke | --quick]

--train and --validation are a pipeline workdir's data folders, e.g. after
``diffdef experiment --exp retraction_10demos --workdir W``: ``W/data/retraction-train10-*/train``
and ``W/data/retraction-test-*/validation``. ``--seeds`` repeats every row per seed (the training
seed, which also seeds the prior fit and the sampling keys).

Each row trains DiffDef (``models.registry`` 'diffdef': ``build_for_data``, ``diffdef_loss``;
its gin settings composed as ``TASK_10demos`` on the cpu preset, so packaging's frame has the
box-centred ``goal_origin``, then the row's overrides) on a task's 10-demo training set
(``--train``) with ``train.loop.train`` (as the pipeline's goal-model stage:
``experiment.stages.stage_goal_model``), fits the model's latent prior
(``models.diffdef_sampling.fit_and_save_model_prior``), draws 6 DDPM goals for each of the
first ``--contexts`` validation contexts with that prior, its latents at the task's evaluation
``z_scale`` (retraction 1.0, packaging 0.1, as the pipeline; ``eval.goals.draw_goals`` in
batches of 20 from ``eval.goals.sampling_key(seed)``, the evaluation's key) and scores them with
``eval.goals.goal_metrics`` (the evaluation's metrics: ``eval.metrics.mode_commitment`` and the
min-over-modes Chamfer of ``eval.metrics``): median sample commitment, share of samples with
commitment >= 0.7 (``eval.report.COMMITTED``), median min-over-modes Chamfer of the servoed
sample 0 (the report's ``goal_chamfer_median``) and of all samples. The test split is never
read. Cost: training wall time (compile included) and steps/s, within this one run, with the
load average at the start and end of each row; rows run one after another, cheapest first, and
every row is written as it finishes (``STEM.partial.json``). The cpu preset
(configs/presets/cpu.gin): 1500 steps, batch 16, 256-point clouds, the paper's widths, lr 2e-3
-> 1e-4.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "src"))

from diffdef_jax import config  # noqa: E402
from diffdef_jax.atomic import write_json, write_text  # noqa: E402
from diffdef_jax.data import splits, store  # noqa: E402
from diffdef_jax.eval import goals  # noqa: E402
from diffdef_jax.eval.report import COMMITTED  # noqa: E402
from diffdef_jax.models import registry  # noqa: E402
from diffdef_jax.models.diffdef_sampling import fit_and_save_model_prior  # noqa: E402
from diffdef_jax.sampling import load_model  # noqa: E402
from diffdef_jax.sim import tasks  # noqa: E402
from diffdef_jax.train.loop import train  # noqa: E402

HALF = (64, 128, 256, 128, 64)
BASE = dict(steps=1500, batch_size=16, lr_init=2e-3, lr_final=1e-4, model={})
#: name -> overrides of the cpu preset (cheapest first)
ROWS = {
    "750 steps": dict(steps=750),
    "half-width CSL, 1500 steps": dict(model=dict(net_widths=HALF)),
    "cpu preset (1500 steps, batch 16)": {},
    "1500 steps, lr 1e-3 -> 5e-5": dict(lr_init=1e-3, lr_final=5e-5),
    "3000 steps": dict(steps=3000),
    "cosine schedule, 3000 steps": dict(steps=3000, model=dict(schedule_kind="cosine")),
    "6000 steps": dict(steps=6000),
    "cosine schedule, 6000 steps": dict(steps=6000, model=dict(schedule_kind="cosine")),
    "12000 steps": dict(steps=12000),
    "24000 steps": dict(steps=24000),
    "cosine schedule, 12000 steps": dict(steps=12000, model=dict(schedule_kind="cosine")),
    "half-width CSL, 4000 steps": dict(steps=4000, model=dict(net_widths=HALF)),
    "1500 steps, batch 32": dict(batch_size=32),
}
SMOKE = {"smoke (5 steps)": dict(steps=5)}  # --smoke: tests this script, measures nothing


def task_of(train_dir) -> str:
    """The task of a ``WORKDIR/data/TASK-train10-KEY/train`` folder."""
    return Path(train_dir).parent.name.split("-")[0]


def load_sets(train_dir: Path, val_dir: Path, contexts: int):
    arrays, _ = store.read_dataset(train_dir, fields=["current", "context", "goal",
                                                      "context_id"])
    arrays = splits.take_demos(arrays, 10)
    data = {k: arrays[k] for k in ("current", "context", "goal")}
    val, _ = store.read_dataset(val_dir)
    c = min(contexts, len(val["current"]))
    return data, {k: v[:c] for k, v in val.items()}


def run_row(name: str, over: dict, data: dict, val: dict, workdir: Path, seed: int = 0,
            z_scale: float = 1.0) -> dict:
    cfg = {**BASE, **over}
    entry = registry.get("diffdef")
    load0 = list(os.getloadavg())
    model = entry.build(data, **cfg["model"]) if cfg["model"] else entry.build(data)
    ckpt = workdir / "ckpt"
    t0 = time.perf_counter()
    train(model, entry.loss, entry.training_arrays(data), steps=cfg["steps"],
          batch_size=cfg["batch_size"], workdir=str(ckpt), seed=seed, lr_init=cfg["lr_init"],
          lr_final=cfg["lr_final"], checkpoint_every=cfg["steps"], progress=False,
          tensorboard=False)
    train_s = time.perf_counter() - t0
    trained = load_model(ckpt)
    prior = fit_and_save_model_prior(trained, ckpt, data["current"], data["context"],
                                     data["goal"], seed=seed)
    return {
        "row": name, "seed": seed, "steps": cfg["steps"], "batch_size": cfg["batch_size"],
        "lr_init": cfg["lr_init"], "lr_final": cfg["lr_final"],
        "net_widths": list(trained.config["net_widths"]),
        "goal_origin": trained.config.get("goal_origin", "current"),
        "schedule_kind": trained.config.get("schedule_kind", "linear"),
        "train_wall_s": train_s, "steps_per_s": cfg["steps"] / train_s,
        **score(trained, prior, val, seed, z_scale),
        "load_start": load0, "load_end": list(os.getloadavg()),
    }


def score(model, prior, val: dict, seed: int, z_scale: float, sampler: str = "ddpm",
          steps: int | None = None) -> dict:
    """6 goals per validation context (``eval.goals.draw_goals``, batches of 20, from the
    evaluation's key for seed ``seed``, ``eval.goals.sampling_key``; latents ``z_scale`` times
    the spread of ``prior``; DDPM, or ``sampler`` 'ddim' with ``steps`` and η = 0) and their
    goal metrics (``eval.goals.goal_metrics``)."""
    t1 = time.perf_counter()
    samples = goals.draw_goals("diffdef", model, val["current"], val["context"],
                               goals.sampling_key(seed), num_samples=6, batch_size=20,
                               sampler=sampler, steps=steps, z_scale=z_scale,
                               latent_prior=prior)
    sample_s = time.perf_counter() - t1
    gm = goals.goal_metrics(samples, val["goals"], val["mode_values"])
    com = np.asarray(gm["sample_commitment"], np.float64)
    fin = com[np.isfinite(com)]
    return {
        "z_scale": float(z_scale), "sampler": sampler, "sampler_steps": steps,
        "sample_wall_s": sample_s,
        "contexts": int(len(val["current"])), "samples_per_context": 6,
        "commitment_median": float(np.median(fin)) if fin.size else None,
        "committed_pct": 100.0 * float(np.mean(fin >= COMMITTED)) if fin.size else None,
        "goal_chamfer_median_mm2": 1e6 * float(np.median(gm["goal_chamfer"])),
        "sample_chamfer_median_mm2": 1e6 * float(np.median(gm["sample_chamfer"])),
    }


def quality_cells(r: dict) -> str:
    """A :func:`score` row's goal-quality columns as markdown cells: commitment median,
    committed %, goal Chamfer and all-sample Chamfer medians (mm²); '-' where undefined."""
    cm = "-" if r["commitment_median"] is None else f"{r['commitment_median']:.2f}"
    cp = "-" if r["committed_pct"] is None else f"{r['committed_pct']:.1f}"
    return (f"{cm} | {cp} | {r['goal_chamfer_median_mm2']:.1f} | "
            f"{r['sample_chamfer_median_mm2']:.1f}")


def step_costs(data: dict, names, rounds: int = 5) -> dict:
    """Seconds per training step (best of ``rounds`` interleaved repetitions, compile excluded)
    of each row's configuration, all measured in one run, with the load at start and end: the
    rows' relative cost, free of the load changes between the rows' training runs."""
    sys.path.insert(0, str(ROOT / "bench"))
    from diffdef_jax.train.state import create_state, make_optimizer, make_train_step
    from train_step_profile import Clock

    entry = registry.get("diffdef")
    arrays = {k: jax.numpy.asarray(v) for k, v in entry.training_arrays(data).items()}
    load0 = list(os.getloadavg())
    clock = Clock(1024)
    seen = {}
    for name in names:
        cfg = {**BASE, **ROWS[name]}
        sig = (tuple(sorted(cfg["model"].items())), cfg["batch_size"])
        if sig in seen:
            continue
        model = entry.build(data, **cfg["model"]) if cfg["model"] else entry.build(data)
        tx = make_optimizer(cfg["steps"], lr_init=cfg["lr_init"], lr_final=cfg["lr_final"])
        gd, st = create_state(model, tx)
        step = make_train_step(gd, entry.loss, tx, cfg["batch_size"])
        holder, key = [st], jax.random.key(0)

        def one(step=step, holder=holder, key=key):
            holder[0], m = step(holder[0], arrays, key)
            return m["loss"]
        clock.add(name, one)
        seen[sig] = name
    clock.run(rounds)
    return {"s_per_step": {n: clock.best(n) for n in seen.values()},
            "same_as": {n: seen[(tuple(sorted({**BASE, **ROWS[n]}["model"].items())),
                                 {**BASE, **ROWS[n]}["batch_size"])] for n in names},
            "load_start": load0, "load_end": list(os.getloadavg()), "rounds": rounds}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", nargs="+", default=None, choices=list(ROWS))
    ap.add_argument("--out", default=str(ROOT / "bench" / "results"))
    ap.add_argument("--name", default="diffdef_budget")
    ap.add_argument("--train", default=None, help="a workdir's data/retraction-train10-*/train")
    ap.add_argument("--validation", default=None,
                    help="a workdir's data/retraction-test-*/validation (never the test split)")
    ap.add_argument("--seeds", nargs="+", type=int, default=[0],
                    help="training seeds; every row runs once per seed (default: 0)")
    ap.add_argument("--contexts", type=int, default=100)
    ap.add_argument("--smoke", "--quick", action="store_true", dest="smoke",
                    help="one 5-step row on 4 contexts (tests the script, measures nothing)")
    ap.add_argument("--render", default=None, metavar="PARTIAL_JSON",
                    help="write STEM.json/.md from a run's STEM.partial.json (a run stopped "
                         "early: its finished rows, the others listed as not run)")
    ap.add_argument("--conclusion", default=None, help="with --render: a paragraph to add")
    ap.add_argument("--step-cost", action="store_true",
                    help="with --render: also time each row's training step in one run")
    args = ap.parse_args(argv)
    if args.render:
        import json

        part = json.loads(Path(args.render).read_text())
        done = {x["row"] for x in part["rows"]}
        part["not_run"] = [n for n in ROWS if n not in done]
        part.setdefault("load_end", list(os.getloadavg()))
        if args.conclusion:
            part["conclusion"] = args.conclusion
        if args.step_cost:
            if args.train is None:
                raise SystemExit("--step-cost needs --train")
            data, _ = load_sets(Path(args.train), Path(args.validation), 1)
            part["step_cost"] = step_costs(data, [x["row"] for x in part["rows"]])
        write_json(Path(args.out) / f"{args.name}.json", part)
        write_text(Path(args.out) / f"{args.name}.md", render_md(part))
        print(render_md(part))
        return 0
    rows_def = SMOKE if args.smoke else ROWS
    if args.smoke:
        args.contexts, args.rows = 4, None
    if args.train is None or args.validation is None:
        raise SystemExit("--train and --validation are required (a workdir's data folders)")
    if Path(args.validation).name != "validation":
        raise SystemExit("--validation must be a validation split (never the test split)")
    data, val = load_sets(Path(args.train), Path(args.validation), args.contexts)
    task = task_of(args.train)
    config.compose(f"{task}_10demos")  # DiffDef's gin settings as the pipeline's (e.g. goal_origin)
    z_scale = tasks.get(task).z_scale  # as the pipeline's evaluation
    out = Path(args.out)
    meta = {"command": "python " + " ".join([Path(sys.argv[0]).name,
                                              *(argv if argv is not None else sys.argv[1:])]),
            "jax": jax.__version__, "cpu_count": os.cpu_count(),
            "device": f"{jax.devices()[0].platform}: {jax.devices()[0].device_kind}",
            "matmul_precision": str(jax.config.jax_default_matmul_precision),
            "train": args.train,
            "validation": args.validation, "load_start": list(os.getloadavg())}
    rows = []
    for seed in args.seeds:
        for name in args.rows or list(rows_def):
            with tempfile.TemporaryDirectory(prefix="diffdef_budget_") as tmp:
                rows.append(run_row(name, rows_def[name], data, val, Path(tmp), seed=seed,
                                    z_scale=z_scale))
            print(rows[-1], flush=True)
            write_json(out / f"{args.name}.partial.json", {**meta, "rows": rows})
    meta["load_end"] = list(os.getloadavg())
    result = {**meta, "rows": rows}
    write_json(out / f"{args.name}.json", result)
    (out / f"{args.name}.partial.json").unlink(missing_ok=True)
    write_text(out / f"{args.name}.md", render_md(result))
    print(render_md(result))
    return 0


def render_md(r: dict) -> str:
    task = task_of(r["train"])
    dev = r.get("device", "cpu")
    where = f"the {r['cpu_count']}-core CPU" if dev.startswith("cpu") else dev.split(": ")[-1]
    md = [f"# DiffDef training budgets on {where} ({task}, 10 demos, validation split)",
          "", f"Command: `{r['command']}`; jax {r['jax']}, device {dev}, matmul precision "
          f"{r.get('matmul_precision')}, {r['cpu_count']} CPUs; load average "
          f"{r['load_start']} at the start, {r.get('load_end')} at the end. DiffDef's frame "
          f"origin: {r['rows'][0].get('goal_origin', 'current') if r['rows'] else '-'}. "
          "Goals: 6 DDPM "
          f"samples per validation context with the model's fitted latent prior, latents at "
          f"{r['rows'][0].get('z_scale', 1.0) if r['rows'] else '-'} times its spread (the "
          f"task's evaluation z_scale; rows without it used 1.0); commitment "
          f">= {COMMITTED} = committed. Times include compilation and are from one run on a "
          "shared CPU (compare rows of this run only).", "",
          "| config | seed | steps | batch | train s | steps/s | commitment median | committed % | "
          "goal Chamfer median (mm²) | all-sample Chamfer median (mm²) | load start → end |",
          "|---|---|---|---|---|---|---|---|---|---|---|"]
    for x in r["rows"]:
        md.append(f"| {x['row']} | {x.get('seed', 0)} | {x['steps']} | {x['batch_size']} "
                  f"| {x['train_wall_s']:.0f} "
                  f"| {x['steps_per_s']:.2f} | {quality_cells(x)} | {x['load_start'][0]:.1f} → "
                  f"{x['load_end'][0]:.1f} |")
    sc = r.get("step_cost")
    if sc:
        per = {n: sc["s_per_step"][sc["same_as"][n]] for n in sc["same_as"]}
        ref_name = next((n for n in per if n.startswith("cpu preset")), next(iter(per)))
        parts = [f"{n}: {t:.3f} s/step ({t / per[ref_name]:.2f}x)" for n, t in per.items()]
        md += ["", "Training-step cost of each row's configuration, measured in one separate "
               f"run (best of {sc['rounds']} interleaved repetitions, compile excluded; load "
               f"{sc['load_start'][0]:.1f} → {sc['load_end'][0]:.1f}; ratios to "
               f"'{ref_name}'): " + "; ".join(parts) + "."]
    if r.get("not_run"):
        md += ["", "Not run (the run was stopped for time): " + "; ".join(r["not_run"]) + "."]
    if r.get("conclusion"):
        md += ["", r["conclusion"]]
    return "\n".join(md) + "\n"


if __name__ == "__main__":
    sys.exit(main())
