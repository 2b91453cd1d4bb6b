"""DiffDef's reverse sampling, latent bank and fitted latent prior (the implementation of
``diffdef_jax.sampling``).

``sample_goals`` runs the reverse diffusion (one jitted ``lax.scan``) for many goals per context
in the model's diffusion frame; ``latent_bank`` encodes training goals into their posteriors.

The model's own latent prior (``fit_latent_prior``). With the KL weight of the original (1e-3)
the training posteriors q(z | goal) do not fill N(0, I) (the "prior hole": N(0, I) draws land
where the noise predictor was never trained). After training, a diagonal Gaussian mixture of
``DiffDef.prior_components`` components is fitted by EM to the training posteriors (each
posterior a Gaussian: the M-step's variance adds the posteriors' own variances), and saved beside
the checkpoints as ``latent_prior.npz`` (``save_latent_prior`` / ``load_latent_prior``): a
density of K components, not the training set itself (the latent bank, one component per demo,
stays as an ablation). ``prior_components = 0`` keeps N(0, I).
The public API and its documentation are :mod:`diffdef_jax.sampling`.
"""

from __future__ import annotations

import functools
import os

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from diffdef_jax import atomic
from diffdef_jax.clouds import load_cloud
from diffdef_jax.diffusion.samplers import SAMPLERS, run_sampler
from diffdef_jax.normalize import denormalize, normalize

_TRACES = [0]


def trace_count() -> int:
    """Number of times the jitted sampler has been traced in this process."""
    return _TRACES[0]


@functools.partial(
    jax.jit, static_argnames=("graphdef", "num_samples", "num_points", "sampler", "steps"))
def _sample(graphdef, state, key, current, context, z_scale, eta, bank, prior, *, num_samples,
            num_points, sampler, steps):
    _TRACES[0] += 1
    model = nnx.merge(graphdef, state)
    model.eval()  # BatchNorm (if any) uses its running statistics
    sched = model.schedule

    def one(key, cur, ctx):
        cur_n, ctx_n, frame = normalize(cur, ctx)
        cond = model.condition(cur_n[None], ctx_n[None])
        cond = jnp.broadcast_to(cond, (num_samples, cond.shape[-1]))
        kz, ks = jax.random.split(key)
        if bank is None and prior is None:
            z = z_scale * jax.random.normal(kz, (num_samples, model.zdim))
        elif bank is None:  # the fitted mixture: a component, then its Gaussian
            logits, means, logvars = prior
            ki, ke = jax.random.split(kz)
            i = jax.random.categorical(ki, logits, shape=(num_samples,))
            eps = jax.random.normal(ke, (num_samples, model.zdim))
            z = means[i] + z_scale * jnp.exp(0.5 * logvars[i]) * eps
        else:
            mu, logvar = bank
            ki, ke = jax.random.split(kz)
            i = jax.random.randint(ki, (num_samples,), 0, mu.shape[0])
            eps = jax.random.normal(ke, (num_samples, model.zdim))
            z = mu[i] + z_scale * jnp.exp(0.5 * logvar[i]) * eps
        eps_fn = lambda x, t: model.eps(x, t, z, cond)
        x = run_sampler(sampler, eps_fn, sched, ks, (num_samples, num_points, 3), steps, eta)
        return denormalize(model.x_to_goal(x, ctx_n), frame)

    return jax.vmap(one)(jax.random.split(key, current.shape[0]), current, context)


def sample_bytes(config: dict | None, num_samples: int, num_points: int,
                 num_contexts: int = 1) -> int:
    """Bytes ``sample_goals`` needs, about: the widest noise-predictor layer's input and output
    for every point of every sample (a DiffDef ``config``'s ``*widths``; 512 when unknown) plus
    the clouds themselves."""
    widths = [int(w) for k, v in (config or {}).items() if str(k).endswith("widths")
              and isinstance(v, (list, tuple)) for w in v if isinstance(w, int)]
    width = max(widths, default=512)
    return int(num_contexts) * int(num_samples) * int(num_points) * 4 * (2 * width + 16)


def sample_goals(
    model,
    key: jax.Array,
    current,
    context,
    num_samples: int = 16,
    sampler: str = "ddpm",
    steps: int | None = None,
    z_scale: float = 1.0,
    *,
    eta: float = 0.0,
    num_points: int | None = None,
    latent_bank: tuple | None = None,
    latent_prior=None,
) -> jax.Array:
    """Sample goal clouds from a DiffDef ``model``.

    ``current`` / ``context``: arrays or ``.npy`` / ``.ply`` paths, ``(N, 3)`` and ``(M, 3)``
    (→ result ``(num_samples, num_points, 3)``) or ``(B, N, 3)`` and ``(B, M, 3)`` (→
    ``(B, num_samples, num_points, 3)``), in any frame; the result is in the same frame.
    ``sampler``: "ddpm" (all T steps, variance β̃_t) or "ddim" (``steps`` strided steps, default
    T, noise ``eta``). ``num_points`` defaults to the current cloud's N. ``z_scale`` scales the
    latent prior (DiffDef used 1.0 for retraction, 0.1 for packaging).
    """
    if sampler not in SAMPLERS:
        raise ValueError(f"unknown sampler {sampler!r}; choose one of {SAMPLERS}")
    if isinstance(num_samples, bool) or int(num_samples) < 1:
        raise ValueError(f"num_samples must be >= 1, got {num_samples}")
    T = model.schedule.num_steps
    if sampler == "ddpm" and steps not in (None, T):
        raise ValueError(f"ddpm runs all {T} steps; got steps={steps} (use sampler='ddim')")
    if sampler == "ddim" and steps is not None and not 1 <= int(steps) <= T:
        raise ValueError(f"ddim steps must be in [1, {T}], got {steps}")
    cur = load_cloud(current, "current")
    ctx = load_cloud(context, "context")
    if cur.ndim != ctx.ndim or (cur.ndim == 3 and cur.shape[0] != ctx.shape[0]):
        raise ValueError(f"current {cur.shape} and context {ctx.shape} must both be single "
                         "clouds or batches of the same size")
    batched = cur.ndim == 3
    if not batched:
        cur, ctx = cur[None], ctx[None]
    if num_points is None:
        npts = int(cur.shape[1])
    elif isinstance(num_points, bool) or int(num_points) != num_points or int(num_points) < 1:
        raise ValueError(f"num_points must be an int >= 1 (or None: the current cloud's N), "
                         f"got {num_points!r}")  # 0 is an error, not "the default"
    else:
        npts = int(num_points)
    if not (np.isfinite(eta) and eta >= 0):
        raise ValueError(f"eta (DDIM noise) must be a finite number >= 0, got {eta!r}")
    if not np.isfinite(z_scale) or z_scale < 0:
        raise ValueError(f"z_scale must be a finite number >= 0, got {z_scale!r}")
    if latent_bank is not None and latent_prior is not None:
        raise ValueError("give latent_bank or latent_prior, not both")
    bank = None if latent_bank is None else check_latent_bank(latent_bank, model.zdim)
    prior = None
    if latent_prior is not None:
        p = check_latent_prior(latent_prior, model.zdim)
        prior = (jnp.log(jnp.asarray(p["weights"])), jnp.asarray(p["means"]),
                 jnp.asarray(p["logvars"]))
    graphdef, state = nnx.split(model)
    out = _sample(graphdef, state, key, jnp.asarray(cur), jnp.asarray(ctx),
                  jnp.float32(z_scale), jnp.float32(eta), bank, prior,
                  num_samples=int(num_samples),
                  num_points=npts, sampler=sampler,
                  steps=None if sampler == "ddpm" else int(steps or T))
    return out if batched else out[0]


@functools.partial(jax.jit, static_argnames=("graphdef",))
def _encode(graphdef, state, current, context, goal):
    model = nnx.merge(graphdef, state)
    model.eval()
    _, context_n, goal_n, _ = normalize(current, context, goal)
    return model.encode_goal(model.goal_to_x(goal_n, context_n))


def latent_bank(model, current, context, goal, batch_size: int = 100) -> tuple[np.ndarray, ...]:
    """Encode training examples ``(B, N, 3)`` / ``(B, M, 3)`` / ``(B, N_g, 3)`` into the goal
    posteriors ``(mu, logvar)``, each ``(B, zdim)`` float32, for ``sample_goals(latent_bank=)``.
    Each goal is normalised in its own current cloud's frame, as in training."""
    cur, ctx, goal = (load_cloud(x, n, batched=True) for x, n in (
        (current, "current"), (context, "context"), (goal, "goal")))
    if not len(cur) == len(ctx) == len(goal):
        raise ValueError(f"latent_bank: current {cur.shape}, context {ctx.shape} and goal "
                         f"{goal.shape} must have the same number of examples")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    graphdef, state = nnx.split(model)
    parts = [_encode(graphdef, state, jnp.asarray(cur[i:i + batch_size]),
                     jnp.asarray(ctx[i:i + batch_size]), jnp.asarray(goal[i:i + batch_size]))
             for i in range(0, len(cur), batch_size)]
    mu, logvar = (np.concatenate([np.asarray(p[j], np.float32) for p in parts]) for j in (0, 1))
    return mu, logvar


def check_latent_bank(bank, zdim: int) -> tuple[jnp.ndarray, jnp.ndarray]:
    """``(mu, logvar)`` or a ``.npz`` path with ``mu`` and ``logvar``: validated ``(L, zdim)``
    float32 arrays (ValueError naming the problem otherwise)."""
    if isinstance(bank, (str, os.PathLike)):
        want = "an .npz file with arrays 'mu' and 'logvar' (an experiment's eval/latent_bank.npz)"
        try:
            loaded = np.load(bank, allow_pickle=False)
        except (OSError, ValueError, EOFError) as e:
            raise ValueError(f"latent bank {bank}: cannot be read as {want} "
                             f"({type(e).__name__}: {e})") from None
        if not isinstance(loaded, np.lib.npyio.NpzFile):
            raise ValueError(f"latent bank {bank}: a single array ({type(loaded).__name__}); "
                             f"expected {want}")
        with loaded as f:
            try:
                bank = (f["mu"], f["logvar"])
            except (KeyError, ValueError, OSError) as e:
                raise ValueError(f"latent bank {bank}: expected {want}; has "
                                 f"{sorted(f.files)} ({type(e).__name__})") from None
    try:
        mu, logvar = (np.asarray(x, np.float32) for x in bank)
    except (TypeError, ValueError) as e:
        raise ValueError(f"latent_bank must be (mu, logvar), got {type(bank).__name__}: {e}") \
            from None
    if mu.ndim != 2 or mu.shape != logvar.shape or mu.shape[0] < 1 or mu.shape[1] != zdim:
        raise ValueError(f"latent bank: mu {mu.shape} and logvar {logvar.shape} must both be "
                         f"(L >= 1, zdim={zdim})")
    if not (np.all(np.isfinite(mu)) and np.all(np.isfinite(logvar))):
        raise ValueError("latent bank: mu/logvar contain NaN or inf")
    return jnp.asarray(mu), jnp.asarray(logvar)


LATENT_PRIOR_FILE = "latent_prior.npz"


def fit_latent_prior(mu, logvar, num_components: int, seed: int = 0,
                     iters: int = 200, min_var: float = 1e-6) -> dict:
    """A diagonal Gaussian mixture fitted by EM to posteriors ``N(mu_i, exp(logvar_i))``.

    Responsibilities come from the posterior means; the M-step's variance of component k is
    the responsibility-weighted mean of ``σ_i² + (μ_i - m_k)²`` (the second moment of the
    posteriors, not only of their means). Initialised with k-means++ on the means (``seed``).
    ``num_components`` is capped at the number of posteriors; with 1 it is the moment-matched
    Gaussian. Returns ``{"weights" (K,), "means" (K, D), "logvars" (K, D)}`` float32.
    """
    mu = np.asarray(mu, np.float64)
    var = np.exp(np.asarray(logvar, np.float64))
    n, d = mu.shape
    k = max(1, min(int(num_components), n))
    rng = np.random.default_rng(seed)
    centres = [mu[rng.integers(n)]]
    for _ in range(1, k):
        d2 = np.min([((mu - c) ** 2).sum(-1) for c in centres], axis=0)
        centres.append(mu[rng.choice(n, p=d2 / d2.sum())] if d2.sum() > 0
                       else mu[rng.integers(n)])
    means = np.stack(centres)
    second = var[:, None, :] + (mu[:, None, :] - means[None]) ** 2  # (n, K, D)
    variances = np.maximum(second.mean(0), min_var)
    weights = np.full(k, 1.0 / k)
    prev = -np.inf
    for _ in range(iters):
        ll = (np.log(weights)[None] - 0.5 * (np.log(2 * np.pi * variances)[None]
              + (mu[:, None, :] - means[None]) ** 2 / variances[None]).sum(-1))  # (n, K)
        top = ll.max(1, keepdims=True)
        resp = np.exp(ll - top)
        total = float((np.log(resp.sum(1)) + top[:, 0]).sum())
        resp /= resp.sum(1, keepdims=True)
        nk = resp.sum(0) + 1e-12
        weights = nk / n
        means = resp.T @ mu / nk[:, None]
        second = var[:, None, :] + (mu[:, None, :] - means[None]) ** 2
        variances = np.maximum((resp[..., None] * second).sum(0) / nk[:, None], min_var)
        if abs(total - prev) < 1e-6 * max(1.0, abs(total)):
            break
        prev = total
    return {"weights": weights.astype(np.float32), "means": means.astype(np.float32),
            "logvars": np.log(variances).astype(np.float32)}


def fit_model_prior(model, current, context, goal, seed: int = 0) -> dict | None:
    """The model's latent prior fitted to the posteriors of its training examples, or None when
    ``model.config['prior_components']`` is 0 (N(0, I))."""
    k = int(model.config.get("prior_components", 0))
    if k == 0:
        return None
    mu, logvar = latent_bank(model, current, context, goal)
    return fit_latent_prior(mu, logvar, k, seed=seed)


def fit_and_save_model_prior(model, workdir, current, context, goal,
                             seed: int = 0) -> dict | None:
    """Fit the model's latent prior to its training examples' posteriors (``fit_model_prior``)
    and save it in ``workdir`` beside the checkpoints; None (nothing written) for a model
    without one. Both ``diffdef train`` and the experiment's goal-model stage end with this."""
    prior = fit_model_prior(model, current, context, goal, seed=seed)
    if prior is not None:
        save_latent_prior(workdir, prior)
    return prior


def save_latent_prior(workdir, prior: dict) -> None:
    """Write ``prior`` to ``<workdir>/latent_prior.npz`` atomically (beside the checkpoints)
    and record it in the digest of the newest checkpoint (``workdir_files.seal_file``: the
    prior belongs to that step's model)."""
    import io

    from diffdef_jax.workdir_files import seal_file

    buf = io.BytesIO()
    np.savez(buf, **{k: np.asarray(prior[k], np.float32) for k in ("weights", "means",
                                                                    "logvars")})
    atomic.write_bytes(os.path.join(os.fspath(workdir), LATENT_PRIOR_FILE), buf.getvalue())
    seal_file(workdir, LATENT_PRIOR_FILE)


def load_latent_prior(workdir, zdim: int | None = None) -> dict | None:
    """The fitted prior saved in ``workdir`` (None if there is none), checked first against
    its record in the newest checkpoint's digest (``workdir_files.check_sealed``: a changed
    prior, or one fitted to an older step, is a one-line ValueError naming the file). ``zdim``:
    the latent size the prior must have (None: not checked)."""
    from diffdef_jax.workdir_files import check_sealed

    path = os.path.join(os.fspath(workdir), LATENT_PRIOR_FILE)
    if not os.path.exists(path):
        return None
    check_sealed(workdir, LATENT_PRIOR_FILE)
    return check_latent_prior(path, zdim)


def check_latent_prior(prior, zdim: int | None) -> dict:
    """A fitted prior (dict or ``.npz`` path): validated float32 ``weights (K,)`` summing to 1,
    ``means`` and ``logvars`` ``(K, zdim)``; ValueError naming the problem (and the file)
    otherwise."""
    where = f"latent prior {prior}" if isinstance(prior, (str, os.PathLike)) else "latent prior"
    if isinstance(prior, (str, os.PathLike)):
        import zipfile
        import zlib

        try:
            with np.load(prior, allow_pickle=False) as f:
                prior = {k: f[k] for k in ("weights", "means", "logvars")}
        except (OSError, ValueError, EOFError, KeyError, AttributeError, TypeError,
                zipfile.BadZipFile, zlib.error) as e:
            detail = str(e).strip().splitlines()[0][:200] if str(e).strip() else ""
            raise ValueError(f"latent prior {prior}: cannot be read as an .npz with weights, "
                             f"means, logvars ({type(e).__name__}: {detail})") from None
    try:
        w, m, lv = (np.asarray(prior[k], np.float32) for k in ("weights", "means", "logvars"))
    except (TypeError, KeyError, ValueError) as e:
        raise ValueError(f"latent_prior must have weights, means, logvars: {e}") from None
    if (w.ndim != 1 or m.ndim != 2 or m.shape != lv.shape or m.shape[0] != w.shape[0]
            or w.shape[0] < 1 or (zdim is not None and m.shape[1] != zdim)):
        raise ValueError(f"{where}: weights {w.shape}, means {m.shape}, logvars {lv.shape} "
                         f"must be (K,), (K, zdim={zdim}), (K, zdim)")
    if not all(np.all(np.isfinite(a)) for a in (w, m, lv)) or np.any(w < 0) \
            or abs(float(w.sum()) - 1.0) > 1e-4:
        raise ValueError(f"{where}: non-finite values or weights not summing to 1")
    return {"weights": w, "means": m, "logvars": lv}
