"""How close can a perfect sampler of the valid goals get to the nearest demonstrated goal?

Usage: python bench/goal_chamfer_oracle.py --data W/data/TASK-test-KEY [--splits validation test]
       [--trials results/EXP-cpu/trials.npz ...] [--out bench/results] [--name STEM]

The reports' goal Chamfer is the Chamfer distance from a predicted goal to the NEAREST of a
context's K demonstrated goals (``eval.metrics.chamfer``, the cloud the pipeline stores). Where
the valid goals form a continuum (packaging: any yaw), a sample drawn from the true distribution
lands between the K demonstrated ones, so its Chamfer to the nearest is not 0. This measures it
on the demonstrations themselves: each demonstrated goal plays the sample, held out, and is
scored against the nearest of the context's other goals; with m of them kept (m = 1 .. K-1) the
median shows how the number falls as more goals are demonstrated (K = 4: m = 3 is the held-out
case, one goal fewer than a real sample is scored against). No model, no simulation.

``--trials``: committed experiments run on the ``--trials-split`` split of ``--data`` (default
test); each one's servoed goal (``predicted_goal``) is split against its nearest demonstrated
goal into the centroid offset (mm), the Chamfer once that offset is removed (the shape's error)
and the vertical spread (std of z, mm) of the predicted and the demonstrated cloud; medians over
trials.
"""

from __future__ import annotations

import argparse
import itertools
import sys
from pathlib import Path

import jax
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "src"))

from diffdef_jax.atomic import write_json, write_text  # noqa: E402
from diffdef_jax.data import store  # noqa: E402
from diffdef_jax.eval.metrics import chamfer  # noqa: E402


def pairwise(goals: np.ndarray) -> np.ndarray:
    """``goals (C, K, N, 3)`` → Chamfer distances ``(C, K, K)`` between each context's goals."""
    f = jax.jit(jax.vmap(jax.vmap(chamfer, (None, 0)), (0, None)))
    return np.stack([np.asarray(f(g, g), np.float64) for g in goals])


def held_out(d: np.ndarray, m: int) -> np.ndarray:
    """Per context and held-out goal k: the mean over the subsets of m other goals of the
    Chamfer to the nearest goal in the subset, ``(C, K)``."""
    c, k = d.shape[:2]
    out = np.zeros((c, k))
    for i in range(k):
        others = [j for j in range(k) if j != i]
        subs = list(itertools.combinations(others, m))
        out[:, i] = np.mean([d[:, i, list(s)].min(-1) for s in subs], axis=0)
    return out


def decompose(trials: dict, test: dict) -> dict:
    """Medians over the trials of the centroid offset and centred Chamfer of the predicted goal
    to its nearest demonstrated goal, and of both clouds' vertical spread."""
    index = {int(c): i for i, c in enumerate(test["context_id"])}
    rows = []
    for pred, cid in zip(trials["predicted_goal"], trials["context_id"], strict=True):
        goals = test["goals"][index[int(cid)]]
        k = int(np.argmin([float(chamfer(pred, g)) for g in goals]))
        off = pred.mean(0) - goals[k].mean(0)
        rows.append((float(chamfer(pred, goals[k])), float(np.linalg.norm(off)),
                     float(chamfer(pred - off, goals[k])), pred[:, 2].std(), goals[k][:, 2].std()))
    m = np.median(np.asarray(rows), 0)
    return {"chamfer_mm2": 1e6 * m[0], "centroid_offset_mm": 1e3 * m[1],
            "centred_chamfer_mm2": 1e6 * m[2], "z_std_predicted_mm": 1e3 * m[3],
            "z_std_demonstrated_mm": 1e3 * m[4], "trials": len(rows)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="a test_set stage folder: W/data/TASK-test-KEY")
    ap.add_argument("--splits", nargs="+", default=["validation", "test"])
    ap.add_argument("--trials", nargs="*", default=[],
                    help="results/EXP-cpu/trials.npz files of experiments on --trials-split")
    ap.add_argument("--trials-split", default="test", choices=["validation", "test"],
                    help="the split the --trials experiments ran on (default: test)")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results"))
    ap.add_argument("--name", default="goal_chamfer_oracle")
    args = ap.parse_args(argv)
    task = Path(args.data).name.split("-")[0]
    cmd = "python bench/goal_chamfer_oracle.py " + " ".join(argv if argv is not None
                                                            else sys.argv[1:])
    res = {"command": cmd, "task": task, "splits": {}}
    for split in args.splits:
        arrays, _ = store.read_dataset(Path(args.data) / split, fields=["goals"])
        goals = np.asarray(arrays["goals"], np.float32)
        if goals.shape[1] < 2:
            raise SystemExit(f"{split}: {goals.shape[1]} goal per context, need >= 2")
        d = pairwise(goals)
        res["splits"][split] = {
            "contexts": int(goals.shape[0]), "goals_per_context": int(goals.shape[1]),
            "points": int(goals.shape[2]),
            "median_mm2_by_kept": {m: 1e6 * float(np.median(held_out(d, m)))
                                   for m in range(1, goals.shape[1])}}
    if args.trials:
        demos, _ = store.read_dataset(Path(args.data) / args.trials_split,
                                      fields=["goals", "context_id"])
        res["trials_split"] = args.trials_split
        res["trials"] = {str(t): decompose(dict(np.load(t)), demos) for t in args.trials}
    write_json(Path(args.out) / f"{args.name}.json", res)
    md = [f"# Goal Chamfer of a perfect sampler ({task}): a held-out demonstrated goal",
          "", f"Command: `{cmd}`. Each demonstrated goal, held out, scored against the nearest "
          "of m of its context's other demonstrated goals (mean over the subsets of size m; "
          "median over goals and contexts, mm², the reports' Chamfer on the stored clouds).",
          "", "| split | contexts | goals / context | " + " | ".join(
              f"m = {m}" for m in range(1, goals.shape[1])) + " |",
          "|---|---|---|" + "---|" * (goals.shape[1] - 1)]
    for split, s in res["splits"].items():
        md.append(f"| {split} | {s['contexts']} | {s['goals_per_context']} | " + " | ".join(
            f"{v:.1f}" for v in s["median_mm2_by_kept"].values()) + " |")
    if args.trials:
        md += ["", f"Committed experiments on the {args.trials_split} split: the servoed goal "
               "against its nearest "
               "demonstrated goal (medians over trials).", "",
               "| trials | goal Chamfer (mm²) | centroid offset (mm) | Chamfer with the offset "
               "removed (mm²) | vertical spread, predicted / demonstrated (mm) |",
               "|---|---|---|---|---|"]
        for t, r in res["trials"].items():
            md.append(f"| {Path(t).parent.name} | {r['chamfer_mm2']:.1f} | "
                      f"{r['centroid_offset_mm']:.1f} | {r['centred_chamfer_mm2']:.1f} | "
                      f"{r['z_std_predicted_mm']:.1f} / {r['z_std_demonstrated_mm']:.1f} |")
    write_text(Path(args.out) / f"{args.name}.md", "\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
