"""Deterministic splits: nested training sets (10 ⊂ 100 ⊂ 1000 demos) and a disjoint test set.

How demos are laid out makes nesting free. A split is a *stream* of contexts: context ``i`` of
the ``"train"`` stream of seed ``s`` is drawn from ``context_key(s, "train", i)``, the ``"test"``
stream from a different ``fold_in`` branch, so test contexts come from keys disjoint from every
training key. The ``"validation"`` stream (contexts with every mode's goal, like the test set,
for choosing settings) is a third branch: its keys are disjoint from the test and training keys
of the same seed (``tests/test_validation_split.py`` checks the contexts never coincide).
Each training context yields ``modes_per_context`` demos (one per expert strategy,
adjacent records, both strategies of a context kept together); demo ``j`` is strategy
``j % K`` of context ``j // K``. A dataset of ``n`` demos therefore holds the first ``n`` demos of
the stream, and the 10-demo set is a prefix of the 100-demo set, which is a prefix of the
1000-demo set, whether they are generated separately or cut from one large dataset
(``take_demos``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import jax
import numpy as np

#: fold_in constants separating the context streams of one seed.
STREAMS = {"train": 0x7A11, "test": 0x7E57, "validation": 0x7A1D}
DEFAULT_TRAIN_SIZES = (10, 100, 1000)
DEFAULT_TEST_CONTEXTS = 100


def _check_split(split: str) -> None:
    if split not in STREAMS:
        raise ValueError(f"unknown split {split!r} (use one of {', '.join(STREAMS)})")


def context_key(seed: int, split: str, index: int, attempt: int = 0) -> jax.Array:
    """The key of context ``index`` (resample ``attempt``) of ``split`` for ``seed``."""
    _check_split(split)
    if index < 0 or attempt < 0:
        raise ValueError(f"context index and attempt must be >= 0, got {index}, {attempt}")
    key = jax.random.fold_in(jax.random.key(int(seed)), STREAMS[split])
    return jax.random.fold_in(jax.random.fold_in(key, int(index)), int(attempt))


def context_keys(
    seed: int, split: str, indices: Sequence[int], attempts: Sequence[int] | None = None
):
    """Stacked keys for several contexts (vmappable by the samplers)."""
    indices = np.asarray(indices, dtype=np.int64)
    attempts = np.zeros_like(indices) if attempts is None else np.asarray(attempts, np.int64)
    if indices.shape != attempts.shape:
        raise ValueError(f"indices {indices.shape} and attempts {attempts.shape} differ in shape")
    return jax.numpy.stack(
        [context_key(seed, split, int(i), int(a)) for i, a in zip(indices, attempts, strict=True)]
    )


def contexts_for_demos(num_demos: int, modes_per_context: int) -> int:
    """How many contexts ``num_demos`` demos need (the last one may be partly used)."""
    if num_demos <= 0:
        raise ValueError(f"the number of demos must be positive, got {num_demos}")
    if modes_per_context <= 0:
        raise ValueError(f"modes_per_context must be positive, got {modes_per_context}")
    return -(-num_demos // modes_per_context)


def demo_layout(num_demos: int, modes_per_context: int) -> tuple[np.ndarray, np.ndarray]:
    """``(context_index, strategy)`` of demos ``0..num_demos-1`` in dataset order."""
    contexts_for_demos(num_demos, modes_per_context)
    j = np.arange(num_demos)
    return (j // modes_per_context).astype(np.int32), (j % modes_per_context).astype(np.int32)


def take_demos(arrays: Mapping[str, np.ndarray], num_demos: int) -> dict[str, np.ndarray]:
    """The first ``num_demos`` records: the nested training subset of that size.

    Raises ``ValueError`` if the dataset is smaller, or if its records are not in stream order
    (context ids non-decreasing), which is what makes prefixes nested and keeps a context's
    strategies together.
    """
    n = len(next(iter(arrays.values())))
    if not 0 < num_demos <= n:
        raise ValueError(f"cannot take {num_demos} demos from a dataset of {n}")
    if "context_id" in arrays:
        cid = np.asarray(arrays["context_id"])
        if np.any(np.diff(cid) < 0):
            raise ValueError("records are not ordered by context_id; prefixes would not nest")
    return {k: v[:num_demos] for k, v in arrays.items()}


def nested_subsets(
    arrays: Mapping[str, np.ndarray], sizes: Sequence[int] = DEFAULT_TRAIN_SIZES
) -> dict[int, dict[str, np.ndarray]]:
    """``{size: take_demos(arrays, size)}`` for increasing ``sizes`` (nested by construction)."""
    sizes = list(sizes)
    if sizes != sorted(set(sizes)):
        raise ValueError(f"sizes must be strictly increasing, got {sizes}")
    return {s: take_demos(arrays, s) for s in sizes}
