"""Which pillow sizes does the fixed box hold at every yaw? The packaging expert per size x relative
yaw, on MuJoCo C (one thread), at the expert's own squeeze law (``PackagingExpert.squeeze_of``).

Usage: python bench/packaging_size_probe.py [--values 0.72,0.8,...] [--out bench/results]

For every (sx, sy) of ``--values`` x ``--values`` whose long side stays along x, 3 contexts (box at
(0.21, 0.03), box yaws 0.4, -1.3, 2.2 rad) demonstrate 12 relative yaws over 0-90 deg (pi/22
apart; the box and the pillow are symmetric under quarter and half turns, so these cover every
yaw). Reported per size: the expert's success (coverage >= 99 %, stable), the lowest coverage and
the largest yaw error (the released pillow's long-axis yaw minus the demonstrated one, modulo pi).
Writes ``packaging_size_probe.{json,md}``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "src"))

from diffdef_jax.atomic import write_json, write_text  # noqa: E402
from diffdef_jax.sim import PillowConfig, build_scene, experts  # noqa: E402
from diffdef_jax.sim.backends import Simulator  # noqa: E402
from diffdef_jax.sim.tasks import packaging as pk  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--values", default="0.72,0.8,0.85,0.9,1.0,1.05,1.1,1.2")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results"))
    args = ap.parse_args(argv)
    vals = sorted(float(v) for v in args.values.split(","))
    lo, hi = vals[0], vals[-1]
    # boxes from 0.2 m: clear of the largest pillow probed
    rng = pk.PackagingRanges(distance=(0.2, 0.25), pillow_scale=((lo, hi), (lo, hi)))
    cfg = PillowConfig(ranges=rng)
    scene = build_scene("packaging", cfg)
    sim = Simulator(scene, "c", nthread=1)
    ex = experts.make_expert("packaging")
    rel = np.arange(12) * np.pi / 22
    sizes = [(x, y) for x in vals for y in vals if (cfg.nx - 1) * x >= (cfg.ny - 1) * y]
    n = 3 * len(sizes)
    ctx = pk.PackagingContext(box_pos=np.tile([0.21, 0.03, 0.0], (n, 1)),
                              box_yaw=np.tile([0.4, -1.3, 2.2], len(sizes)),
                              goal_yaw=np.tile(rel.reshape(3, 4), (len(sizes), 1)),
                              pillow_scale=np.repeat(np.array(sizes), 3, 0))
    t0 = time.perf_counter()
    try:
        start = sim.reset(ctx)
        res = [ex(sim, start, k) for k in range(ex.num_strategies)]
    finally:
        sim.close()
    shape = (len(sizes), 12)
    ok = np.stack([r.success for r in res], 1).reshape(shape)
    cov = np.stack([r.metrics["coverage"] for r in res], 1).reshape(shape)
    err = np.abs(np.stack([r.metrics["yaw_error"] for r in res], 1)).reshape(shape)
    rows = [dict(scale=list(s), success_pct=round(100 * float(ok[i].mean()), 1),
                 coverage_min_pct=round(100 * float(cov[i].min()), 1),
                 yaw_error_max_rad=round(float(err[i].max()), 3),
                 yaw_error_by_rel_yaw_rad=[round(float(e), 3) for e in err[i]])
            for i, s in enumerate(sizes)]
    out = dict(command="python bench/packaging_size_probe.py " + " ".join(argv or sys.argv[1:]),
               seconds=round(time.perf_counter() - t0, 1), expert=repr(ex),
               rel_yaw_deg=[round(float(np.rad2deg(r)), 1) for r in rel], rows=rows,
               scene=repr(cfg))
    md = ["# Packaging: expert per pillow size x relative yaw", "",
          f"Command: `{out['command']}` ({out['seconds']} s, MuJoCo C, one thread). Relative "
          f"yaws (deg): {', '.join(f'{d:g}' for d in out['rel_yaw_deg'])}; 3 box poses per size. "
          "Success: coverage >= 99 % after the release (the expert's own criterion; it does not "
          "look at the yaw). Yaw error: the released pillow's long-axis yaw minus the "
          "demonstrated one, modulo pi.", "",
          "| scale x | scale y | expert success | coverage (min) | yaw error max (rad) |",
          "|---|---|---|---|---|"]
    md += [f"| {r['scale'][0]:g} | {r['scale'][1]:g} | {r['success_pct']} % | "
           f"{r['coverage_min_pct']} % | {r['yaw_error_max_rad']} |" for r in rows]
    md += ["", f"Expert: `{out['expert']}`", ""]
    write_json(Path(args.out) / "packaging_size_probe.json", out)
    write_text(Path(args.out) / "packaging_size_probe.md", "\n".join(md))
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
