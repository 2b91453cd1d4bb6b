"""How close can a perfect sampler of the valid goals get to the nearest demonstrated goal?

Usage: python bench/goal_chamfer_oracle.py --data W/data/TASK-test-KEY [--splits validation test]
       [--out bench/results] [--name STEM]

The reports' goal Chamfer is the Chamfer distance from a predicted goal to the NEAREST of a
context's K demonstrated goals (``eval.metrics.chamfer``, the cloud the pipeline stores). Where
the valid goals form a continuum (packaging: any yaw), a sample drawn from the true distribution
lands between the K demonstrated ones, so its Chamfer to the nearest is not 0. This measures it
on the demonstrations themselves: each demonstrated goal plays the sample, held out, and is
scored against the nearest of the context's other goals; with m of them kept (m = 1 .. K-1) the
median shows how the number falls as more goals are demonstrated (K = 4: m = 3 is the held-out
case, one goal fewer than a real sample is scored against). No model, no simulation.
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="a test_set stage folder: W/data/TASK-test-KEY")
    ap.add_argument("--splits", nargs="+", default=["validation", "test"])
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
    write_text(Path(args.out) / f"{args.name}.md", "\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
