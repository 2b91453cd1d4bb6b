"""Host-side input checks shared by the simulator's public entry points.

Each raises ``ValueError`` naming the offending input, so a user mistake (a string, an object,
a complex or ragged array where numbers belong) never reaches JAX or MuJoCo.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def as_numeric(x, name: str, kinds: str = "iuf"):
    """``x`` checked to be an array whose dtype kind is in ``kinds`` (b bool, i/u int, f float).

    Arrays (numpy or jax) are returned as they are (no device copy); anything else is converted
    with ``np.asarray``. ValueError naming ``name`` for strings, objects, complex, ragged lists.
    """
    if hasattr(x, "dtype") and hasattr(x, "shape"):
        a = x
    else:
        try:
            a = np.asarray(x)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{name} is not a numeric array ({e})") from None
    try:
        kind = np.dtype(a.dtype).kind
        if kind == "V" and jnp.issubdtype(a.dtype, jnp.floating):  # bfloat16 and friends
            kind = "f"
    except TypeError:  # e.g. jax PRNG key arrays
        kind = "?"
    if kind not in kinds:
        raise ValueError(f"{name} must be a real numeric array, got dtype {a.dtype}")
    return a
