"""The stage runner: cache keys, completion markers and resumption.

A stage writes its outputs into its directory, then ``COMPLETE.json`` (atomically, last) holding
its key; a stage whose marker holds the current key is skipped ("reusing ..."). An unfinished
stage (a ``STARTED.json`` with the same key but no marker) is re-run in place, so training
resumes from its latest checkpoint; a directory left by another key is cleared before the stage
runs again.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
import time
from collections.abc import Callable, Mapping
from pathlib import Path

from diffdef_jax import atomic, locks

MARKER = "COMPLETE.json"
STARTED = "STARTED.json"


@dataclasses.dataclass(frozen=True)
class StageResult:
    """What :func:`run_stage` did: ``reused`` True when a finished stage was skipped."""

    name: str
    directory: Path
    key: str
    reused: bool
    summary: dict
    seconds: float


def stage_key(
    name: str, config_text: str, upstream: Mapping[str, str] = (), version: int = 1
) -> str:
    """Hash of the stage name, its version, its config subset and its upstream stages' keys."""
    h = hashlib.sha256()
    h.update(f"stage={name}\nversion={version}\n".encode())
    for k in sorted(dict(upstream)):
        h.update(f"upstream {k}={dict(upstream)[k]}\n".encode())
    h.update(config_text.encode())
    return h.hexdigest()[:16]


def read_marker(directory: str | Path) -> dict | None:
    """The completion marker of a stage directory, or None when absent or unreadable."""
    path = Path(directory) / MARKER
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError, UnicodeDecodeError):
        return None


def is_complete(directory: str | Path, key: str) -> bool:
    """True iff ``directory`` holds a completion marker for ``key``."""
    m = read_marker(directory)
    return bool(m) and m.get("key") == key


def _prepare(directory: Path, key: str, log: Callable[[str], None], name: str) -> None:
    """Make ``directory`` ready to (re)run stage ``key``: clear what another key left there."""
    if not directory.exists():
        directory.mkdir(parents=True)
        return
    started = directory / STARTED
    try:
        prev = json.loads(started.read_text()).get("key")
    except (FileNotFoundError, json.JSONDecodeError, UnicodeDecodeError, AttributeError):
        prev = None
    marker = read_marker(directory)
    if prev == key and not marker:
        log(f"[{name}] resuming unfinished stage in {directory}")
        return
    if prev is None and marker is None:
        if any(directory.iterdir()):
            raise ValueError(
                f"stage {name}: {directory} exists and is not a pipeline stage directory "
                f"(no {STARTED}); move it away or choose another --workdir"
            )
        return
    log(f"[{name}] configuration changed (key {prev} -> {key}): clearing {directory}")
    shutil.rmtree(directory)
    directory.mkdir(parents=True)


def run_stage(
    name: str,
    directory: str | Path,
    key: str,
    fn: Callable[[Path], Mapping | None],
    *,
    config_text: str = "",
    force: bool = False,
    log: Callable[[str], None] = print,
) -> StageResult:
    """Run ``fn(directory)`` unless a marker for ``key`` exists; write the marker last.

    ``fn`` writes its outputs under ``directory`` and returns a JSON-able summary, which is kept
    in the marker. ``force`` re-runs a finished stage (its directory is cleared first). The
    stage holds ``diffdef_jax.locks.dir_lock(directory)`` throughout: a concurrent run of the
    same stage raises ``locks.LockHeld`` naming the holder.
    """
    directory = Path(directory)
    with locks.dir_lock(directory, f"stage {name}"):  # a second run: LockHeld, at once
        marker = read_marker(directory)
        if not force and marker and marker.get("key") == key:
            log(f"[{name}] reusing {directory} (key {key})")
            return StageResult(name, directory, key, True, marker.get("summary") or {}, 0.0)
        if force and directory.exists() and (marker or (directory / STARTED).exists()):
            shutil.rmtree(directory)
        _prepare(directory, key, log, name)
        atomic.write_json(directory / STARTED, {"stage": name, "key": key, "started": _now()})
        if config_text:
            atomic.write_text(directory / "stage_config.txt", config_text)
        log(f"[{name}] running -> {directory}")
        t0 = time.perf_counter()
        summary = dict(fn(directory) or {})
        seconds = time.perf_counter() - t0
        atomic.write_json(
            directory / MARKER,
            {"stage": name, "key": key, "finished": _now(), "seconds": seconds, "summary": summary},
        )
        log(f"[{name}] done in {seconds:.1f} s")
        return StageResult(name, directory, key, False, summary, seconds)


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def stage_state(directory: str | Path, key: str) -> str:
    """"finished", "unfinished" (started with this key), "stale" or "missing"."""
    directory = Path(directory)
    marker = read_marker(directory)
    if marker and marker.get("key") == key:
        return "finished"
    if (directory / STARTED).exists() and not marker:
        try:
            same = json.loads((directory / STARTED).read_text()).get("key") == key
        except (json.JSONDecodeError, OSError, UnicodeDecodeError, AttributeError):
            same = False
        return "unfinished" if same else "stale"
    return "stale" if directory.exists() else "missing"
