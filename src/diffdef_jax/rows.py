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
