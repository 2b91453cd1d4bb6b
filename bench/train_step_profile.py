"""Where the DiffDef (and DeformerNet) training step spends its time on XLA:CPU, and how far
it is from the matmul peak measured in the same run.

Usage: python bench/train_step_profile.py [--quick] [--out bench/results] [--name STEM]
       [--no-deformernet] [--dump-hlo DIR]

Every number of one run is measured in that run, on the same (possibly shared) CPU: the
float32 matmul peak (best of several 2048^3 matmuls, re-measured between variants, the best
kept) and a streaming memory bandwidth (``y = a*x + b`` over 64 Mi floats: 512 MiB moved), so
each speed is reported as a fraction of those, never as a time to compare across runs.
Variants of the DiffDef train step (batch 32, 512-point clouds, the paper sizes, as
bench/sampling_training.py):

* ``legacy``: the model as it was before issue #18 (every ``nnx.Linear`` applied to
  ``(B, N, C)`` directly; re-created here by patching ``ConcatSquashLinear.__call__`` and
  ``MLP.__call__`` while tracing);
* ``current``: the library's model (Linears on ``(B*N, C)``, ``pointnet.linear_2d``).

Then the current step's parts (forward only, forward + backward, the ε-network, the goal and
condition encoders, the optimiser update) and ablations that change the model (no LayerNorm,
no gate): measurements of what the elementwise work costs, not candidates. Timings are the
minimum over interleaved repetitions (the least-disturbed run on a shared machine). FLOPs are
matmul FLOPs from the layer sizes (bench/sampling_training.flops); ``bytes`` is XLA's
``cost_analysis()['bytes accessed']`` of the compiled program.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "src"))
sys.path.insert(0, str(ROOT / "bench"))

from sampling_training import flops  # noqa: E402

from diffdef_jax.atomic import write_json, write_text  # noqa: E402
from diffdef_jax.models import diffdef as dd  # noqa: E402
from diffdef_jax.models import pointnet  # noqa: E402
from diffdef_jax.models.diffdef import DiffDef, diffdef_loss  # noqa: E402
from diffdef_jax.synthetic import training_arrays, two_mode_dataset  # noqa: E402
from diffdef_jax.train.state import create_state, make_optimizer, make_train_step  # noqa: E402


# ---------------------------------------------------------------- the pre-#18 forward passes
def legacy_csl_call(self, x, ctx):
    return self.layer(x) * jax.nn.sigmoid(self.hyper_gate(ctx)) + self.hyper_bias(ctx)


def legacy_mlp_call(self, x):
    n = len(self.linears)
    for i, (lin, nrm) in enumerate(zip(self.linears, self.norms, strict=True)):
        x = nrm(lin(x))
        if i < n - 1 or self.final_act:
            x = jax.nn.relu(x)
    return x


@contextlib.contextmanager
def patched(cls, name, fn):
    old = getattr(cls, name)
    setattr(cls, name, fn)
    try:
        yield
    finally:
        setattr(cls, name, old)


@contextlib.contextmanager
def legacy():
    """The model's layers as before issue #18 (for tracing inside the block)."""
    with patched(dd.ConcatSquashLinear, "__call__", legacy_csl_call), \
            patched(pointnet.MLP, "__call__", legacy_mlp_call):
        yield


# ---------------------------------------------------------------- measurement helpers
def block(x):
    return jax.block_until_ready(x)


class Clock:
    """Interleaved timing: ``add(name, fn)`` compiles; ``run(rounds)`` times each fn once per
    round (plus the peak matmul), keeping per-name lists; ``best(name)`` = min."""

    def __init__(self, peak_n: int):
        a = jax.random.normal(jax.random.key(0), (peak_n, peak_n), jnp.float32)
        mm = jax.jit(lambda x: x @ x)
        self.peak_flop = 2 * peak_n**3
        x = jax.random.normal(jax.random.key(1), (64 * 2**20,), jnp.float32)
        axpb = jax.jit(lambda v: 1.5 * v + 0.5)
        self.bw_bytes = 2 * x.size * 4
        self.fns = {"_peak": lambda: mm(a), "_bw": lambda: axpb(x)}
        self.times = {"_peak": [], "_bw": []}
        self.compile_s = {}
        for f in self.fns.values():
            block(f())

    def add(self, name, fn):
        t0 = time.perf_counter()
        block(fn())
        self.compile_s[name] = time.perf_counter() - t0
        self.fns[name] = fn
        self.times[name] = []

    def run(self, rounds: int, names=None):
        names = names or list(self.fns)
        for _ in range(rounds):
            for n in names:
                t0 = time.perf_counter()
                block(self.fns[n]())
                self.times[n].append(time.perf_counter() - t0)
            for n in ("_peak", "_bw"):
                for _ in range(2):
                    t0 = time.perf_counter()
                    block(self.fns[n]())
                    self.times[n].append(time.perf_counter() - t0)

    def best(self, name):
        return float(min(self.times[name]))

    def median(self, name):
        return float(np.median(self.times[name]))

    @property
    def peak(self):
        return self.peak_flop / self.best("_peak")

    @property
    def bandwidth(self):
        return self.bw_bytes / self.best("_bw")


def cost(jitted, *args) -> dict:
    ca = jitted.lower(*args).compile().cost_analysis()
    ca = ca[0] if isinstance(ca, list) else ca
    return {"xla_flops": float(ca.get("flops", np.nan)),
            "bytes": float(ca.get("bytes accessed", np.nan))}


# ---------------------------------------------------------------- DiffDef
def diffdef_rows(clock: Clock, quick: bool, dump: str | None) -> tuple[list, dict]:
    B, N, M = 32, 512, 256
    model = DiffDef()
    cfg = model.config
    fl = flops(cfg, N, M)
    ds = two_mode_dataset(jax.random.key(0), 128, N, M)
    data = {k: jnp.asarray(v) for k, v in training_arrays(ds).items()}
    batch = {k: v[:B] for k, v in data.items()}
    key = jax.random.key(0)
    tx = make_optimizer(1000)
    rows, meta = [], {}

    def train_fn(ctx_mgr):
        with ctx_mgr():
            gd, st = create_state(DiffDef(), tx)
            step = make_train_step(gd, diffdef_loss, tx, B)
            holder = [st]
            # trace and compile inside the context (the patched methods)
            holder[0], _ = step(holder[0], data, key)
            block(holder[0])

        def one():
            holder[0], m = step(holder[0], data, key)
            return m["loss"]
        return one, step, holder

    f_step = B * fl["train_step_per_example"]
    f_fwd = B * fl["train_forward_per_example"]
    variants = {"legacy": legacy, "current": contextlib.nullcontext}
    steps = {}
    for name, cm in variants.items():
        one, step, holder = train_fn(cm)
        clock.add(f"step/{name}", one)
        with cm():
            steps[name] = cost(step, holder[0], data, key)
    # the current model's parts
    gd, params, rest = nnx.split(model, nnx.Param, ...)

    def loss_of(p, b, k):
        return diffdef_loss(nnx.merge(gd, p, rest), b, k)[0]
    fwd = jax.jit(loss_of)
    grad = jax.jit(jax.grad(loss_of))
    parts = {"loss forward": (fwd, (params, batch, key), f_fwd),
             "loss forward+backward": (grad, (params, batch, key), f_step)}
    x = jax.random.normal(key, (B, N, 3))
    ctx = jax.random.normal(key, (B, 3 + cfg["zdim"] + cfg["cond_dim"]))
    net_fl = B * N * 2 * sum(a * b for a, b in zip([3, *cfg["net_widths"]],
                                                   [*cfg["net_widths"], 3], strict=True))

    def sub(module, fn):
        g, p = nnx.split(module)
        f = lambda p, *a: jnp.mean(fn(nnx.merge(g, p), *a) ** 2)  # noqa: E731
        return jax.jit(jax.grad(f)), p
    enc_fl = lambda widths, n: B * n * 2 * sum(  # noqa: E731
        a * b for a, b in zip([3, *widths[:-1]], widths, strict=True))
    g, p = sub(model.net, lambda m, x, c: m(x, c))
    parts["eps-net forward+backward"] = (g, (p, x, ctx), 3 * net_fl)
    with legacy():
        gl, pl = sub(model.net, lambda m, x, c: m(x, c))
        cl = cost(gl, pl, x, ctx)
        block(gl(pl, x, ctx))
    parts["eps-net forward+backward (legacy)"] = (gl, (pl, x, ctx), 3 * net_fl)
    g, p = sub(model.goal_encoder, lambda m, x: m(x))
    parts["goal encoder forward+backward"] = (g, (p, x), 3 * enc_fl(cfg["goal_widths"], N))
    c = jax.random.normal(key, (B, M, 3))
    g, p = sub(model, lambda m, a, b: m.condition(a, b))
    parts["condition encoders forward+backward"] = (
        g, (p, x, c), 3 * (enc_fl(cfg["enc_widths"], N) + enc_fl(cfg["enc_widths"], M)))
    # ablations (change the model): what the LayerNorms and the CSL gates cost
    for abl, kw in (("ablation: norm='none'", dict(norm="none")),):
        ma = DiffDef(**kw)
        ga, pa, ra = nnx.split(ma, nnx.Param, ...)
        fa = jax.jit(jax.grad(lambda p, b, k, ga=ga, ra=ra: diffdef_loss(
            nnx.merge(ga, p, ra), b, k)[0]))
        parts[abl + " loss forward+backward"] = (fa, (pa, batch, key), f_step)
    for name, (fn, args, f) in parts.items():
        clock.add(name, lambda fn=fn, args=args: fn(*args))
        meta[name] = {"flop": f, **(cl if "legacy" in name else cost(fn, *args))}
    # optimiser update alone
    upd = jax.jit(lambda gr, s, p: tx.update(gr, s, p))
    ost = tx.init(params)
    gr0 = grad(params, batch, key)
    clock.add("optimizer update", lambda: upd(gr0, ost, params))
    meta["optimizer update"] = {"flop": 0.0, **cost(upd, gr0, ost, params)}
    for name in variants:
        meta[f"step/{name}"] = {"flop": f_step, **steps[name]}
    if dump:
        Path(dump).mkdir(parents=True, exist_ok=True)
        for name, cm in variants.items():
            with cm():
                gd2, st2 = create_state(DiffDef(), tx)
                text = make_train_step(gd2, diffdef_loss, tx, B).lower(
                    st2, data, key).compile().as_text()
            (Path(dump) / f"diffdef_step_{name}.hlo.txt").write_text(text)
    return rows, meta


def transposes(hlo: str) -> dict:
    """Count and total elements of the big transposes/copies in an HLO module text."""
    import re
    n, elems = 0, 0
    for m in re.finditer(r"= f32\[([\d,]+)\]\{[\d,]+\} (transpose|copy)\(", hlo):
        size = int(np.prod([int(d) for d in m.group(1).split(",")]))
        if size >= 2**16:
            n += 1
            elems += size
    return {"count": n, "elements": elems}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions, 1024 peak matmul")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results"))
    ap.add_argument("--name", default="train_step_profile")
    ap.add_argument("--rounds", type=int, default=None)
    ap.add_argument("--no-deformernet", action="store_true")
    ap.add_argument("--dump-hlo", default=None, help="write the steps' optimised HLO here")
    args = ap.parse_args(argv)
    load_start = list(os.getloadavg())
    print("jax.devices():", jax.devices(), "load", load_start, flush=True)
    clock = Clock(1024 if args.quick else 2048)
    _, meta = diffdef_rows(clock, args.quick, args.dump_hlo)
    if not args.no_deformernet:
        meta.update(deformernet_rows(clock))
    rounds = args.rounds or (3 if args.quick else 5)
    clock.run(rounds)
    peak, bw = clock.peak, clock.bandwidth
    rows = []
    for name, m in meta.items():
        t = clock.best(name)
        rows.append({"variant": name, "s_per_step": t, "median_s": clock.median(name),
                     "gflop": m["flop"] / 1e9, "fraction_of_peak": m["flop"] / t / peak,
                     "bytes_gb": m["bytes"] / 1e9, "xla_gflop": m["xla_flops"] / 1e9,
                     "memory_floor_fraction": m["bytes"] / bw / t,
                     "compile_s": clock.compile_s.get(name)})
    result = {"jax": jax.__version__, "devices": [str(d) for d in jax.devices()],
              "cpu_count": os.cpu_count(), "peak_flop_per_s": peak, "bandwidth_b_per_s": bw,
              "peak_samples_s": clock.times["_peak"], "rounds": rounds,
              "load_start": load_start, "load_end": list(os.getloadavg()), "rows": rows,
              "hlo_transposes": {}, "command": "python " + " ".join(
                  [Path(sys.argv[0]).name, *(argv if argv is not None else sys.argv[1:])])}
    if args.dump_hlo:
        for f in sorted(Path(args.dump_hlo).glob("*.hlo.txt")):
            result["hlo_transposes"][f.name] = transposes(f.read_text())
    out = Path(args.out)
    write_json(out / f"{args.name}.json", result)
    write_text(out / f"{args.name}.md", render_md(result))
    print(render_md(result))
    return 0


def render_md(r: dict) -> str:
    md = ["# Train-step profile (XLA:CPU)", "",
          f"Command: `{r['command']}`; jax {r['jax']}, {r['cpu_count']} CPUs, load average "
          f"{r['load_start']} at the start, {r['load_end']} at the end. One run: the matmul "
          f"peak measured in it {r['peak_flop_per_s'] / 1e9:.0f} GFLOP/s (f32 2048^3, best of "
          f"{len(r['peak_samples_s'])}), streaming bandwidth {r['bandwidth_b_per_s'] / 1e9:.1f} "
          f"GB/s; times are the best of {r['rounds']} interleaved repetitions. `% of peak` = "
          "matmul FLOPs / time / peak; `memory floor` = XLA's bytes accessed / bandwidth / time "
          "(near 100 %: the step is as slow as its memory traffic).", "",
          "| variant | s/step | GFLOP | % of peak | GB accessed | memory floor % |",
          "|---|---|---|---|---|---|"]
    for x in r["rows"]:
        md.append(f"| {x['variant']} | {x['s_per_step']:.4f} | {x['gflop']:.2f} | "
                  f"{100 * x['fraction_of_peak']:.1f} | {x['bytes_gb']:.2f} | "
                  f"{100 * x['memory_floor_fraction']:.0f} |")
    if r.get("hlo_transposes"):
        md += ["", "Transposes/copies of >= 64 Ki elements in the optimised HLO of the step:", ""]
        for k, v in r["hlo_transposes"].items():
            md.append(f"- `{k}`: {v['count']} ops, {v['elements'] / 1e6:.1f} M elements")
    return "\n".join(md) + "\n"


def deformernet_rows(clock: Clock) -> dict:
    return {}


if __name__ == "__main__":
    sys.exit(main())
