"""Bounds on what a command is asked to make, checked before anything is allocated or simulated.

* Seeds: :data:`SEED_MAX`. ``jax.random.key`` keeps the low 32 bits of a seed (with JAX's
  default 32-bit integers ``key(2**32)`` is ``key(0)`` and ``key(-1)`` is ``key(2**32 - 1)``)
  and raises ``OverflowError`` above int64, so a seed must be an integer in
  ``[0, 2**32 - 1]``; anything else is rejected in one line (never reduced: two different
  seeds would silently give the same run). :func:`seed_arg` is the ``argparse`` type of every
  ``--seed``; :func:`check_seed` the same rule for library callers.
* Memory: :func:`check_memory` compares an estimate of the bytes a request needs (the caller's:
  e.g. records times bytes per record) with the memory available (host RAM, the cgroup's limit
  when there is one, or the accelerator's free memory) and refuses with one line saying how
  much it needs, how much there is and the largest request that fits.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
from pathlib import Path

import numpy as np

#: The largest seed: JAX's PRNG keys are built from 32-bit integers.
SEED_MAX = 2**32 - 1
SEED_RULE = f"an integer in [0, {SEED_MAX}], JAX's 32-bit key space"
SEED_HELP = (f"random seed, {SEED_RULE}; a seed outside it is refused, never reduced (a larger "
             "value would give the run of a smaller one)")


def check_seed(value, what: str = "seed") -> int:
    """``value`` as an int when it is a seed in ``[0, SEED_MAX]``; ValueError otherwise."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{what} {value!r}: expected {SEED_RULE}")
    value = int(value)
    if not 0 <= value <= SEED_MAX:
        raise ValueError(f"{what} {value}: out of range: a seed is {SEED_RULE} (another value "
                         "would alias a seed inside it)")
    return int(value)


def seed_arg(text: str) -> int:
    """``argparse`` type of ``--seed``: usage error (one line, exit 2) outside the key space."""
    try:
        value = int(text, 10)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {SEED_RULE}, got {text!r}") from None
    try:
        return check_seed(value, "")
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e).strip()) from None


# ------------------------------------------------------------------ memory

def _meminfo_available() -> int | None:
    with contextlib.suppress(OSError, ValueError):
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    with contextlib.suppress(OSError, ValueError, AttributeError):
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    return None


def _cgroup_available() -> int | None:
    """What the process's cgroup still allows (v2 ``memory.max``, or v1), None if unlimited."""
    for limit_file, usage_file in (("memory.max", "memory.current"),
                                   ("memory/memory.limit_in_bytes",
                                    "memory/memory.usage_in_bytes")):
        with contextlib.suppress(OSError, ValueError):
            raw = Path("/sys/fs/cgroup", limit_file).read_text().strip()
            if raw == "max":
                return None
            limit = int(raw)
            if limit >= 2**60:  # v1's "unlimited"
                return None
            used = int(Path("/sys/fs/cgroup", usage_file).read_text().strip())
            return max(limit - used, 0)
    return None


def host_memory() -> int | None:
    """Bytes of host memory available to this process (None when unknown)."""
    values = [v for v in (_meminfo_available(), _cgroup_available()) if v is not None]
    return min(values) if values else None


def device_memory() -> tuple[int | None, str]:
    """``(free bytes, "accelerator")`` of the first JAX device, or ``(host_memory(), "host")``
    for the CPU backend (or a backend without memory statistics)."""
    with contextlib.suppress(Exception):
        import jax

        dev = jax.devices()[0]
        if dev.platform != "cpu":
            stats = dev.memory_stats() or {}
            limit = stats.get("bytes_limit")
            if limit:
                return max(int(limit) - int(stats.get("bytes_in_use", 0)), 0), "accelerator"
    return host_memory(), "host"


def fmt_bytes(n: float) -> str:
    for unit, size in (("TiB", 2**40), ("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= size:
            return f"{n / size:.1f} {unit}"
    return f"{int(n)} bytes"


def check_memory(need: float, what: str, *, per_unit: float | None = None,
                 unit: str = "", device: bool = False, available: int | None = None) -> None:
    """ValueError (one line) when ``need`` bytes exceed the memory available.

    ``what`` names the request (e.g. ``"--num 1000000000"``); with ``per_unit`` (bytes of one
    ``unit``, e.g. one record) the message also says how many units would fit. ``device``: the
    accelerator's memory (the host's on the CPU backend). ``available`` overrides the
    measurement (tests). Unknown availability checks nothing."""
    have, where = device_memory() if device else (host_memory(), "host")
    if available is not None:
        have = available
    if have is None or need <= have:
        return
    fits = ""
    if per_unit and per_unit > 0:
        fits = f"; about {max(math.floor(have / per_unit), 0):,} {unit} would fit".rstrip()
    raise ValueError(f"{what}: needs about {fmt_bytes(need)} of memory, more than the "
                     f"{fmt_bytes(have)} of {where} memory available{fits}")
