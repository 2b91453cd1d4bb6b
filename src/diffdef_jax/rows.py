"""Row selection on batched pytrees (host side): every leaf has the batch on its first axis."""

from __future__ import annotations

import jax
import numpy as np


def take_rows(tree, idx):
    """The rows ``idx`` of every leaf, as NumPy arrays."""
    return jax.tree.map(lambda x: np.asarray(x)[idx], tree)


def put_rows(tree, idx, sub):
    """A copy of ``tree`` with rows ``idx`` of every leaf replaced by ``sub``'s (NumPy)."""

    def f(x, y):
        x = np.array(x, copy=True)
        x[idx] = np.asarray(y)
        return x

    return jax.tree.map(f, tree, sub)


def fixed_batch(fn, size: int, *args):
    """``fn(*args)`` evaluated in chunks padded to exactly ``size`` rows (NumPy results).

    XLA's vectorised code can differ in the last bits between batch sizes; one fixed size makes
    every row's numbers independent of how many rows were computed with it (so datasets of 10,
    100 and 1000 demos are exact prefixes of each other).
    """
    n = int(jax.tree.leaves(args)[0].shape[0])
    outs = []
    for lo in range(0, n, size):
        idx = np.minimum(np.arange(lo, lo + size), n - 1)
        keep = min(size, n - lo)
        chunk = jax.tree.map(lambda x, idx=idx: x[idx], args)
        out = fn(*chunk)
        outs.append(jax.tree.map(lambda x, keep=keep: np.asarray(x)[:keep], out))
    return jax.tree.map(lambda *x: np.concatenate(x), *outs)
