"""DiffDef sampling throughput and training speed, next to the FLOP count and the hardware floor.

Usage: python bench/sampling_training.py [--quick] [--out bench/results]
Measures goals/s for 64 goals x 512 points with DDPM (all T = 100 steps) and DDIM (10 and 25
steps), and training iterations/s at batch 256 (DESIGN.md §2 sizes), on whatever device JAX
picks (CPU or GPU; jax.devices() is printed and recorded). The FLOP count is computed from the
layer sizes (matmuls only; 2 FLOP per multiply-add; a training step counted as 3x the forward
pass). The floor is FLOPs / peak: on a CPU the peak is a measured float32 matmul; on a GPU the
dense peak from the datasheet (H100 SXM: ~989 TFLOP/s bf16, ~67 TFLOP/s fp32 without TF32; the
model runs float32). ``--quick`` shrinks the counts (8 goals, batch 32) for a smoke run.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "src"))

from diffdef_jax.atomic import write_json, write_text  # noqa: E402
from diffdef_jax.models.diffdef import DiffDef, diffdef_loss  # noqa: E402
from diffdef_jax.sampling import sample_goals  # noqa: E402
from diffdef_jax.synthetic import training_arrays, two_mode_dataset  # noqa: E402
from diffdef_jax.train.state import create_state, make_optimizer, make_train_step  # noqa: E402

GPU_PEAKS = {"H100": {"bf16": 989e12, "fp32": 67e12, "tf32": 495e12},
             "H200": {"bf16": 989e12, "fp32": 67e12, "tf32": 495e12}}


def mlp_macs(dims) -> int:
    return sum(a * b for a, b in zip(dims[:-1], dims[1:], strict=True))


def flops(cfg: dict, num_points: int, context_points: int) -> dict:
    """Matmul FLOPs of one ε evaluation per sample, one sampled goal, one training example."""
    net = [3, *cfg["net_widths"], 3]
    ctx = 3 + cfg["zdim"] + cfg["cond_dim"]
    per_point = 2 * mlp_macs(net)  # Linear(x) in every CSL layer, per point
    per_sample = 2 * sum(2 * ctx * b for b in net[1:])  # gate + bias from the context vector
    eps_eval = num_points * per_point + per_sample
    enc = 2 * mlp_macs([3, *cfg["enc_widths"]])
    cond = (num_points + context_points) * enc + 2 * 2 * cfg["enc_widths"][-1] * cfg["cond_dim"]
    goal = num_points * 2 * mlp_macs([3, *cfg["goal_widths"]]) + 2 * 2 * mlp_macs(
        [cfg["goal_widths"][-1], *cfg["head_widths"], cfg["zdim"]])
    return {"eps_eval_per_goal": eps_eval, "condition_per_context": cond,
            "train_forward_per_example": goal + cond + eps_eval,
            "train_step_per_example": 3 * (goal + cond + eps_eval)}


def timed(fn, reps: int) -> tuple[float, float]:
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return compile_s, float(np.median(times))


def cpu_peak(n: int = 2048, reps: int = 7) -> float:
    """Best-of-``reps`` float32 matmul rate (the least-disturbed run on a shared machine)."""
    a = jax.random.normal(jax.random.key(0), (n, n), jnp.float32)
    f = jax.jit(lambda x: x @ x)
    jax.block_until_ready(f(a))
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(f(a))
        best = min(best, time.perf_counter() - t0)
    return 2 * n**3 / best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results"))
    args = ap.parse_args(argv)
    dev = jax.devices()[0]
    print("jax.devices():", jax.devices(), flush=True)
    goals, npts, cpts = (8, 512, 256) if args.quick else (64, 512, 256)
    batch, train_reps, reps = (32, 2, 1) if args.quick else (256, 3, 2)

    model = DiffDef()
    cfg = model.config
    T = cfg["num_steps"]
    fl = flops(cfg, npts, cpts)
    if dev.platform == "cpu":
        peak, peak_what = cpu_peak(1024 if args.quick else 2048), "measured f32 matmul"
    else:
        kind = next((k for k in GPU_PEAKS if k in dev.device_kind), None)
        peak = GPU_PEAKS[kind]["fp32"] if kind else float("nan")
        peak_what = f"{dev.device_kind} datasheet fp32 dense (tf32 {GPU_PEAKS.get(kind, {})})"
    print(f"peak {peak / 1e9:.1f} GFLOP/s ({peak_what})", flush=True)

    ds = two_mode_dataset(jax.random.key(0), max(batch, 64), npts, cpts)
    cur, ctx = ds["current"][0], ds["context"][0]
    rows = []
    for sampler, steps in (("ddpm", None), ("ddim", 10), ("ddim", 25)):
        n_steps = steps or T
        fn = lambda s=sampler, k=steps: sample_goals(model, jax.random.key(1), cur, ctx,
                                                     num_samples=goals, sampler=s, steps=k)
        comp, t = timed(fn, reps)
        f = goals * n_steps * fl["eps_eval_per_goal"] + fl["condition_per_context"]
        rows.append({"what": f"sample {sampler} {n_steps} steps", "goals": goals, "points": npts,
                     "compile_s": comp, "seconds": t, "goals_per_s": goals / t, "flop": f,
                     "floor_s": f / peak, "fraction_of_peak": f / peak / t})
        print(rows[-1], flush=True)

    tx = make_optimizer(1000)
    graphdef, state = create_state(model, tx)
    step = make_train_step(graphdef, diffdef_loss, tx, batch)
    data = {k: jnp.asarray(v) for k, v in training_arrays(ds).items()}
    key = jax.random.key(0)
    holder = [state]

    def one_step():
        holder[0], m = step(holder[0], data, key)
        return m["loss"]

    comp, t = timed(one_step, train_reps)
    f = batch * fl["train_step_per_example"]
    rows.append({"what": f"train step batch {batch}", "batch": batch, "points": npts,
                 "compile_s": comp, "seconds": t, "it_per_s": 1 / t, "flop": f,
                 "floor_s": f / peak, "fraction_of_peak": f / peak / t})
    print(rows[-1], flush=True)

    result = {"devices": [str(d) for d in jax.devices()], "device_kind": dev.device_kind,
              "platform": dev.platform, "quick": args.quick, "jax": jax.__version__,
              "model_config": cfg, "flop_counts": fl, "peak_flop_per_s": peak,
              "peak_source": peak_what, "rows": rows,
              "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None}
    out = Path(args.out)
    write_json(out / "sampling_training.json", result)
    md = [f"# DiffDef sampling and training ({dev.device_kind}, {dev.platform}"
          f"{', quick' if args.quick else ''})", "",
          f"Peak: {peak / 1e9:,.1f} GFLOP/s ({peak_what}). FLOPs from layer sizes (matmuls).",
          f"Load average at the end: {result['load_average']} (a shared CPU makes both the "
          "peak and the timings noisy).",
          "", "| what | time (s) | throughput | GFLOP | floor (s) | % of peak | compile (s) |",
          "|---|---|---|---|---|---|---|"]
    for r in rows:
        thr = (f"{r['goals_per_s']:.2f} goals/s" if "goals_per_s" in r
               else f"{r['it_per_s']:.3f} it/s")
        md.append(f"| {r['what']} | {r['seconds']:.3f} | {thr} | {r['flop'] / 1e9:.1f} | "
                  f"{r['floor_s']:.4f} | {100 * r['fraction_of_peak']:.1f} | "
                  f"{r['compile_s']:.1f} |")
    write_text(out / "sampling_training.md", "\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
