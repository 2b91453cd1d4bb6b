"""Retraction tool contacts by tissue yaw, from committed per-trial arrays: is it the predicted
goal or the path to it that touches the tool?

Usage: python bench/collision_by_yaw.py --test-set W/data/retraction-test-KEY/test
       [--results results] [--experiments NAME ...] [--out bench/results] [--name STEM]

Reads each experiment's ``results/NAME-cpu/trials.npz`` (``tool_contact``, ``predicted_goal``,
``final_cloud``, ``context_id`` and the ``tissue_pose_2`` column of ``context_params``, the
tissue's yaw) and the test set the trials were run on (``--test-set``: its ``context`` clouds,
the visible part of the tool, and the demonstrated ``goals``), and reports per experiment and
per yaw bin the contact rate and the smallest distance from the tool cloud to (a) the servoed
predicted goal, (b) the final cloud and (c) the nearest demonstrated goal, for the trials that
touched the tool and those that did not. A goal far from the tool in a trial that touched it
means the path, not the goal, went through the tool. No simulation: numbers from files only.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "src"))

from diffdef_jax.atomic import write_json, write_text  # noqa: E402
from diffdef_jax.data import store  # noqa: E402

EXPERIMENTS = ("retraction_10demos", "retraction_100demos", "retraction_1000demos",
               "retraction_defgoalnet_1000demos")
BINS = ((0.0, 0.3), (0.3, 0.53))  # |tissue yaw| (rad); the scene draws it in +-30 deg


def min_dist(a: np.ndarray, b: np.ndarray) -> float:
    """Smallest distance between the points of clouds ``a (N, 3)`` and ``b (M, 3)``."""
    return float(np.sqrt(((a[:, None] - b[None]) ** 2).sum(-1)).min())


def trial_rows(trials: dict, test: dict) -> np.ndarray:
    """Per trial: contact, |yaw|, goal-, final- and nearest-demo-to-tool distances (m)."""
    names = list(trials["context_param_names"])
    yaw = np.abs(trials["context_params"][:, names.index("tissue_pose_2")])
    index = {int(c): i for i, c in enumerate(test["context_id"])}
    rows = []
    for i, cid in enumerate(trials["context_id"]):
        j = index[int(cid)]
        tool = test["context"][j]
        demo = min(min_dist(g, tool) for g in test["goals"][j])
        rows.append((float(trials["tool_contact"][i]), yaw[i],
                     min_dist(trials["predicted_goal"][i], tool),
                     min_dist(trials["final_cloud"][i], tool), demo))
    return np.asarray(rows)


def summarise(rows: np.ndarray) -> dict:
    out = {"trials": int(len(rows)), "contact_pct": 100.0 * float(rows[:, 0].mean())}
    for flag, label in ((1.0, "touched"), (0.0, "clear")):
        r = rows[rows[:, 0] == flag]
        out[label] = None if not len(r) else {
            "n": int(len(r)), "yaw_median": float(np.median(r[:, 1])),
            "goal_to_tool_mm_median": 1e3 * float(np.median(r[:, 2])),
            "goal_to_tool_mm_min": 1e3 * float(r[:, 2].min()),
            "final_to_tool_mm_median": 1e3 * float(np.median(r[:, 3])),
            "demo_to_tool_mm_median": 1e3 * float(np.median(r[:, 4]))}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--test-set", required=True, help="W/data/retraction-test-KEY/test")
    ap.add_argument("--results", default=str(ROOT / "results"))
    ap.add_argument("--experiments", nargs="+", default=list(EXPERIMENTS))
    ap.add_argument("--out", default=str(ROOT / "bench" / "results"))
    ap.add_argument("--name", default="collision_by_yaw")
    args = ap.parse_args(argv)
    test, _ = store.read_dataset(Path(args.test_set), fields=["context", "goals", "context_id"])
    per, pooled = {}, []
    for name in args.experiments:
        path = Path(args.results) / f"{name}-cpu" / "trials.npz"
        if not path.is_file():
            raise SystemExit(f"{path}: no such trials file")
        rows = trial_rows(dict(np.load(path)), test)
        per[name] = summarise(rows)
        pooled.append(rows)
    allrows = np.concatenate(pooled)
    bins = {f"{lo}-{hi}": summarise(allrows[(allrows[:, 1] >= lo) & (allrows[:, 1] < hi)])
            for lo, hi in BINS}
    cmd = "python bench/collision_by_yaw.py " + " ".join(argv if argv is not None
                                                         else sys.argv[1:])
    result = {"command": cmd, "experiments": per, "pooled_by_yaw": bins}
    write_json(Path(args.out) / f"{args.name}.json", result)
    md = ["# Retraction tool contacts by tissue yaw: the goal or the path?", "",
          f"Command: `{cmd}`. From the committed trials (no simulation). Distances: the "
          "smallest distance (mm) from the tool's visible cloud (the context cloud) to the "
          "servoed predicted goal, to the final cloud and to the nearest demonstrated goal; "
          "medians over the trials that touched the tool / stayed clear.", "",
          "| experiment | trials | contact % | touched: n, goal / final / demo to tool (mm) | "
          "clear: goal / final / demo to tool (mm) |", "|---|---|---|---|---|"]

    def cells(s: dict) -> tuple[str, str]:
        t, c = s["touched"], s["clear"]
        tc = "-" if t is None else (f"{t['n']}: {t['goal_to_tool_mm_median']:.1f} (min "
                                    f"{t['goal_to_tool_mm_min']:.1f}) / "
                                    f"{t['final_to_tool_mm_median']:.1f} / "
                                    f"{t['demo_to_tool_mm_median']:.1f}")
        cc = "-" if c is None else (f"{c['goal_to_tool_mm_median']:.1f} / "
                                    f"{c['final_to_tool_mm_median']:.1f} / "
                                    f"{c['demo_to_tool_mm_median']:.1f}")
        return tc, cc

    for name, s in per.items():
        md.append(f"| {name} | {s['trials']} | {s['contact_pct']:.1f} | " + " | ".join(cells(s))
                  + " |")
    md += ["", "Pooled over the experiments, by |tissue yaw| (rad):", "",
           "| yaw bin | trials | contact % | touched | clear |", "|---|---|---|---|---|"]
    for b, s in bins.items():
        md.append(f"| {b} | {s['trials']} | {s['contact_pct']:.1f} | " + " | ".join(cells(s))
                  + " |")
    write_text(Path(args.out) / f"{args.name}.md", "\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
