"""DiffDef vs DefGoalNet on the synthetic two-mode goal problem, over training budgets.

The central claim of the method on toy data: with two equally valid goals per context, DiffDef's
samples land near *both* modes while a deterministic Chamfer regressor (DefGoalNet) averages
them. For each training budget we train both models on the same data (same seed) and measure on
unseen contexts:

- ``mode_share_min``: the smaller share of DiffDef samples whose nearest mode is mode 0 / 1
  (0.5 = both modes equally often; 0 = collapse onto one mode);
- ``*_chamfer_ratio``: median nearest-mode Chamfer divided by that of the mode average (the
  current patch, which is what an L2 regressor converges to): < 1 is nearer a valid goal;
- ``*_commitment``: where the prediction's centroid sits between the mode average (0) and the
  nearest mode's centroid (1) along the line joining them: DefGoalNet's single goal near 0 is
  "averaging the modes"; DiffDef samples near 1 commit to one mode;
- ``*_clean``: share of samples (DefGoalNet: predictions) within 0.25x the mode average's
  Chamfer of a mode: a clean DefGoalNet prediction has *picked* one mode (mode collapse) rather
  than averaged them;
- ``diffdef_both_clean``: share of contexts where both modes got at least one clean DiffDef
  sample (a single deterministic prediction can never cover both).

``--offset`` is the slide of each goal in patch lengths (``synthetic.two_mode_dataset``): 0.3
makes the two goals overlap the current patch (a Chamfer regressor can sit between them at
little cost), 1.0 (default) separates them completely. ``--width`` / ``--kl-weight`` size the
models; ``--time-features index`` gives DiffDef t / (T - 1) as its time input instead of the
original's β_t (which spans only 1e-4 to 0.02).

Each budget trains DiffDef once per ``--variants`` entry (``old``: the original frame and
schedule; ``new``: the defaults, see ``VARIANTS``) and samples it with each latent prior
(``PRIORS``), plus one DefGoalNet; rows also give the share of samples with commitment ≥ 0.7
and the x_T offset from N(0, I) (``diffusion.schedule.terminal_offset``).

Usage: python bench/two_mode_study.py [--quick] [--steps 500 2000 8000] [--offset 1.0]
       [--width 32] [--kl-weight 1e-3] [--time-features beta|index] [--variants old new]
       [--name two_mode_study] [--out bench/results]
Writes NAME.json and NAME.md. Device-agnostic (prints jax.devices()).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import jax
import numpy as np

from diffdef_jax import atomic
from diffdef_jax.diffusion.schedule import terminal_offset
from diffdef_jax.eval.metrics import mode_commitment
from diffdef_jax.geometry import chamfer
from diffdef_jax.models.defgoalnet import DefGoalNet, defgoalnet_loss, predict_goal
from diffdef_jax.models.diffdef import build_for_data, diffdef_loss
from diffdef_jax.models.diffdef_sampling import fit_model_prior
from diffdef_jax.normalize import normalize
from diffdef_jax.sampling import latent_bank, sample_goals
from diffdef_jax.synthetic import training_arrays, two_mode_dataset
from diffdef_jax.train.loop import train


def mode_distances(clouds, modes):
    """(C, S, N, 3) clouds vs (C, K, N, 3) modes -> (C, S, K) Chamfer."""
    return np.asarray(jax.jit(jax.vmap(jax.vmap(lambda s, m: jax.vmap(
        lambda mk: chamfer(s, mk))(m), in_axes=(0, None))))(clouds, modes))


#: DiffDef configurations compared (``--variants``): "old" is the original frame (the current
#: cloud's) and schedule (β 1e-4 → 0.02, ᾱ_T = 0.36); "new" the defaults (the goal frame fitted
#: to the training goals, β_T = 0.12, ᾱ_T = 0.002, a 4-component prior fitted to the posteriors).
VARIANTS = {
    "old": dict(fit_frame=False, beta_T=0.02, prior_components=0),
    "new": dict(fit_frame=True, beta_T=0.12, prior_components=4),
    # one factor at a time (the prior rows of each come from its sampling with each prior)
    "frame_only": dict(fit_frame=True, beta_T=0.02, prior_components=4),
    "schedule_only": dict(fit_frame=False, beta_T=0.12, prior_components=4),
}
#: Latent priors evaluated on each trained model: its own ("model": the fitted mixture, or
#: N(0, I) when it has none), N(0, I), and the training posteriors (the aggregate ablation).
PRIORS = ("model", "normal", "aggregate")


def diffdef_metrics(x, modes, average, d_avg):
    """Goal-quality metrics of DiffDef samples ``x`` (C, S, N, 3)."""
    d = mode_distances(x, modes)  # (C, S, 2)
    share0 = float((d.argmin(-1) == 0).mean())
    commit = mode_commitment(x, modes, average, min_separation=0.0)  # (C, S)
    clean = d.min(-1) < 0.25 * d_avg[:, None]  # (C, S)
    both = np.stack([(clean & (d.argmin(-1) == k)).any(-1) for k in (0, 1)]).all(0)
    return dict(
        mode_share_min=min(share0, 1 - share0),
        chamfer=float(np.median(d.min(-1))),
        chamfer_ratio=float(np.median(np.median(d.min(-1), axis=1) / d_avg)),
        commitment=float(np.median(commit)),
        commitment_ge_07=float((commit >= 0.7).mean()),
        clean=float(clean.mean()),
        both_clean=float(both.mean()),
    )


def run(steps_list, n_train, num_points, width, batch, num_contexts, num_samples, seed,
        offset=1.0, kl_weight=1e-3, time_features="beta", variants=("old", "new")):
    train_set = two_mode_dataset(jax.random.key(seed), n_train, num_points, 16, offset=offset,
                                 bearing_jitter=0.3)
    test = two_mode_dataset(jax.random.key(seed + 1), num_contexts, num_points, 16,
                            offset=offset, bearing_jitter=0.3)
    modes, average = test["goal_modes"], test["current"]
    d_avg = mode_distances(average[:, None], modes).min(-1)[:, 0]  # (C,)
    cur, ctx, goal, _ = normalize(train_set["current"], train_set["context"], train_set["goal"])
    normed = {"current": np.asarray(cur), "context": np.asarray(ctx), "goal": np.asarray(goal)}
    w = width
    rows = []
    for steps in steps_list:
        dg = DefGoalNet(num_out_points=num_points, hidden=(2 * w, 2 * w), num_points=(16, 8),
                        num_neighbors=(8, 8), mlps=((w,), (w,)), global_mlp=(2 * w,), seed=seed)
        t0 = time.perf_counter()
        train(dg, defgoalnet_loss, normed, steps=steps, batch_size=batch, seed=seed,
              lr_init=2e-3, lr_final=1e-4, progress=False)
        t_dg = time.perf_counter() - t0
        pred = np.asarray(predict_goal(dg, test["current"], test["context"]))[:, None]
        dg_d = mode_distances(pred, modes).min(-1)[:, 0]
        dgn = dict(
            defgoalnet_chamfer=float(np.median(dg_d)),
            defgoalnet_chamfer_ratio=float(np.median(dg_d / d_avg)),
            defgoalnet_commitment=float(np.median(
                mode_commitment(pred, modes, average, min_separation=0.0))),
            defgoalnet_clean=float((dg_d / d_avg < 0.25).mean()),
            defgoalnet_train_s=round(t_dg, 1))
        for variant in variants:
            dd = build_for_data(
                train_set, zdim=4, goal_widths=(w, w, 2 * w), head_widths=(w,),
                enc_widths=(w, w, 2 * w), cond_dim=2 * w, net_widths=(w, 2 * w, w),
                kl_weight=kl_weight, time_features=time_features, seed=seed,
                **VARIANTS[variant])
            x0 = dd.diffusion_targets(train_set["current"], train_set["context"],
                                      train_set["goal"])
            off = float(np.median(terminal_offset(dd.schedule, x0)))
            t0 = time.perf_counter()
            train(dd, diffdef_loss, training_arrays(train_set), steps=steps, batch_size=batch,
                  seed=seed, lr_init=2e-3, lr_final=1e-4, progress=False)
            t_dd = time.perf_counter() - t0
            prior = fit_model_prior(dd, train_set["current"], train_set["context"],
                                    train_set["goal"], seed=seed)
            bank = latent_bank(dd, train_set["current"], train_set["context"], train_set["goal"])
            for which in PRIORS:
                if which == "model" and prior is None:
                    continue  # the model's own prior is N(0, I): the "normal" row
                kw = {"model": {"latent_prior": prior}, "normal": {},
                      "aggregate": {"latent_bank": bank}}[which]
                x = np.asarray(sample_goals(dd, jax.random.key(seed + 2), test["current"],
                                            test["context"], num_samples=num_samples, **kw))
                row = dict(steps=steps, variant=variant, prior=which,
                           default=(which == "model" if prior is not None else
                                    which == "normal"),
                           terminal_offset=round(off, 3),
                           **{f"diffdef_{k}": v for k, v in
                              diffdef_metrics(x, modes, average, d_avg).items()},
                           diffdef_train_s=round(t_dd, 1), **dgn)
                print(row, flush=True)
                rows.append(row)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="two short budgets, small sizes")
    ap.add_argument("--steps", type=int, nargs="*", default=None)
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--offset", type=float, default=1.0)
    ap.add_argument("--width", type=int, default=32)
    ap.add_argument("--kl-weight", type=float, default=1e-3)
    ap.add_argument("--time-features", default="beta", choices=("beta", "index"),
                    help="DiffDef's time input: the original β_t, or t / (T - 1)")
    ap.add_argument("--variants", nargs="*", default=["old", "new"], choices=tuple(VARIANTS))
    ap.add_argument("--name", default="two_mode_study", help="output file stem")
    args = ap.parse_args(argv)
    steps = args.steps or ([200, 500] if args.quick else [500, 2000, 8000])
    cfg = dict(n_train=1024, num_points=32, width=args.width, batch=32, num_contexts=16,
               num_samples=32, seed=args.seed, offset=args.offset, kl_weight=args.kl_weight,
               time_features=args.time_features, variants=tuple(args.variants))
    print(jax.devices(), flush=True)
    rows = run(steps, **cfg)
    dev = jax.devices()[0]
    try:
        load = open("/proc/loadavg").read().split()[:3]
    except OSError:
        load = None
    out = dict(benchmark="two_mode_study", device=f"{dev.platform}:{dev.device_kind}",
               host=platform.node(), jax=jax.__version__, load_average=load,
               cpu_count=os.cpu_count(), config=cfg, variants=VARIANTS, rows=rows,
               command="python bench/two_mode_study.py " + " ".join(argv or sys.argv[1:]))
    Path(args.out).mkdir(parents=True, exist_ok=True)
    atomic.write_json(Path(args.out) / f"{args.name}.json", out)
    lines = [
        "# Two-mode study: DiffDef vs DefGoalNet (synthetic)", "",
        f"Run: `{out['command']}` on {out['device']} ({out['cpu_count']} cores, load average "
        f"{' '.join(load or ['?'])} at the end), jax {jax.__version__}. "
        f"Goal offset {cfg['offset']} patch lengths, width {cfg['width']}, "
        f"KL weight {cfg['kl_weight']}, DiffDef time features {cfg['time_features']!r}, "
        f"{cfg['num_contexts']} test contexts x {cfg['num_samples']} samples.", "",
        "Variants: `old` = the original frame (current cloud) and schedule (beta_T 0.02, "
        "alpha_bar_T 0.36); `new` = the goal frame fitted to the training goals, beta_T 0.12 "
        "(alpha_bar_T 0.002), a 4-component Gaussian-mixture prior fitted to the training "
        "posteriors. Prior: `model` = the model's fitted prior, `normal` = N(0, I), "
        "`aggregate` = the training posteriors (ablation); **bold** = the variant's default. "
        "x_T offset: median distance of the training goals' x_T marginal from N(0, I), in std. "
        "Commitment: where a sample's centroid sits between the mode average (0) and the "
        "nearest mode (1). Clean: a sample within 0.25x the mode average's Chamfer of a mode; "
        "both clean: share of contexts with a clean sample of each mode. Chamfer: median "
        "nearest-mode Chamfer (ratio: relative to the mode average's).", "",
        "| steps | variant | prior | x_T offset | commitment median | share commitment >= 0.7 "
        "| min mode share | clean | both modes clean | Chamfer (ratio) | DefGoalNet Chamfer "
        "(ratio) | DefGoalNet commitment | train s (DD / DGN) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        b = "**" if r["default"] else ""
        lines.append(
            f"| {r['steps']} | {b}{r['variant']}{b} | {b}{r['prior']}{b} | "
            f"{r['terminal_offset']:.2f} | {r['diffdef_commitment']:.2f} | "
            f"{r['diffdef_commitment_ge_07']:.2f} | {r['diffdef_mode_share_min']:.2f} | "
            f"{r['diffdef_clean']:.2f} | {r['diffdef_both_clean']:.2f} | "
            f"{r['diffdef_chamfer']:.3g} ({r['diffdef_chamfer_ratio']:.2f}) | "
            f"{r['defgoalnet_chamfer']:.3g} ({r['defgoalnet_chamfer_ratio']:.2f}) | "
            f"{r['defgoalnet_commitment']:.2f} | "
            f"{r['diffdef_train_s']} / {r['defgoalnet_train_s']} |")
    atomic.write_text(Path(args.out) / f"{args.name}.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
