"""The stage runner: cache keys, completion markers and resumption.

A stage writes its outputs into its directory, then ``COMPLETE.json`` (atomically, last) holding
its key and its manifest (``experiment.manifest``: every file it wrote, and the digests of the
upstream stages it read). A stage whose marker holds the current key, whose files match the
manifest and whose recorded inputs are the upstream stages' digests now is skipped ("reusing
..."); a file that differs is a one-line :class:`~diffdef_jax.experiment.manifest.StageModified`
naming it, and an upstream stage that ran again since makes the stage run again (its directory
cleared first). An unfinished stage (a ``STARTED.json`` with the same key and inputs but no
marker) is re-run in place, so training resumes from its latest checkpoint; a directory left by
another key or other inputs is cleared before the stage runs again.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path

from diffdef_jax import atomic, locks
from diffdef_jax.experiment import manifest
from diffdef_jax.experiment.manifest import MARKER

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
    #: The digest of its manifest (``manifest.files_digest``; None: finished without one).
    digest: str | None = None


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


def read_started(directory: str | os.PathLike) -> dict | None:
    """The ``STARTED.json`` of a stage directory, or None when absent or unreadable."""
    try:
        doc = json.loads((Path(directory) / STARTED).read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        return None
    return doc if isinstance(doc, dict) else None


def changed_inputs(record: Mapping | None, inputs: Mapping[str, str | None] | None,
                   upstream_ran: Iterable[str] = ()) -> list[str]:
    """The upstream stages whose digest differs from what ``record`` (a marker or
    ``STARTED.json``) holds under ``inputs``. A record without inputs (written before
    manifests) can only tell that an upstream ran in this invocation (``upstream_ran``)."""
    if inputs is None:
        return []
    rec = (record or {}).get("inputs")
    if not isinstance(rec, dict):
        return sorted(set(upstream_ran) & set(inputs))
    return sorted(u for u in inputs if rec.get(u, "-") != inputs[u])


def _changed(name: str, changed: list[str]) -> str:
    return (f"[{name}] {' and '.join(changed)} {'has' if len(changed) == 1 else 'have'} run "
            "again since this stage started")


def _not_a_stage(name: str, directory: Path) -> ValueError:
    """The refusal to clear a non-empty directory that no stage wrote."""
    return ValueError(f"stage {name}: {directory} exists and is not a pipeline stage directory "
                      f"(no {STARTED}); move it away or choose another --workdir")


def _prepare(directory: Path, key: str, log: Callable[[str], None], name: str,
             inputs: Mapping | None, upstream_ran: Iterable[str]) -> None:
    """Make ``directory`` ready to (re)run stage ``key``: clear what another key (or a run on
    other inputs) left there."""
    if not directory.exists():
        directory.mkdir(parents=True)
        return
    started = read_started(directory)
    prev = started.get("key") if started else None
    marker = read_marker(directory)
    if prev == key and not marker:
        changed = changed_inputs(started, inputs, upstream_ran)
        if not changed:
            log(f"[{name}] resuming unfinished stage in {directory}")
            return
        log(f"{_changed(name, changed)}: clearing {directory}")
        shutil.rmtree(directory)
        directory.mkdir(parents=True)
        return
    if prev is None and marker is None:
        if any(directory.iterdir()):
            raise _not_a_stage(name, directory)
        return
    log(f"[{name}] configuration changed (key {prev} -> {key}): clearing {directory}")
    shutil.rmtree(directory)
    directory.mkdir(parents=True)


def _finished_donor(name: str, directory: Path, key: str, donors: Iterable[str | Path],
                    inputs: Mapping | None) -> tuple[Path, dict] | None:
    """The first of ``donors`` (not ``directory``) finished with ``key``, a manifest, the same
    ``inputs`` and files that match it, with its marker; None if there is none."""
    for d in donors:
        d = Path(d)
        if not d.is_dir() or d.resolve() == directory.resolve():
            continue
        m = read_marker(d)
        if (not m or m.get("key") != key or not manifest.has_manifest(m)
                or changed_inputs(m, inputs)):
            continue
        try:
            manifest.verify(name, d, m)
        except (manifest.StageModified, OSError):
            continue
        return d, m
    return None


def _clear(directory: Path, name: str) -> None:
    """An empty ``directory``: a stage directory (its marker or STARTED.json) is cleared; any
    other non-empty directory is refused, as ``_prepare`` does."""
    if directory.exists():
        if (directory / MARKER).exists() or (directory / STARTED).exists():
            shutil.rmtree(directory)
        elif any(directory.iterdir()):
            raise _not_a_stage(name, directory)
    directory.mkdir(parents=True, exist_ok=True)


def copy_finished(src: str | Path, dst: str | Path, marker: Mapping) -> None:
    """Copy the finished stage ``src`` (its manifest's files) into the empty ``dst``: each file
    hard-linked, or copied where linking fails (another file system); the marker last, with
    ``copied_from``, so an interrupted copy is an unfinished stage of the same key."""
    src, dst = Path(src), Path(dst)
    for rel in marker["files"]:
        target = dst / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.link(src / rel, target)
        except OSError:
            shutil.copy2(src / rel, target)
    atomic.write_json(dst / MARKER, dict(marker) | {"copied_from": str(src)})


def run_stage(
    name: str,
    directory: str | Path,
    key: str,
    fn: Callable[[Path], Mapping | None],
    *,
    config_text: str = "",
    force: bool = False,
    inputs: Mapping[str, str | None] | None = None,
    upstream_ran: Iterable[str] = (),
    verified: Mapping[str, str | None] | None = None,
    donors: Iterable[str | Path] = (),
    log: Callable[[str], None] = print,
) -> StageResult:
    """Run ``fn(directory)`` unless a marker for ``key`` exists; write the marker last.

    ``fn`` writes its outputs under ``directory`` and returns a JSON-able summary, which is kept
    in the marker with the stage's manifest (``experiment.manifest``). ``force`` re-runs a
    finished stage (its directory is cleared first). ``inputs``: ``{upstream stage: digest}`` of
    the stages it reads; a finished stage recorded with other inputs runs again (cleared first).
    ``upstream_ran``: the upstream stages that ran in this invocation (what decides for a
    marker written without inputs). ``verified``: ``{directory: digest}`` of finished stages
    already checked against their manifests in this run (each file is hashed once); others are
    checked here. ``donors``: other directories of the same stage (another run's); where the
    stage would run, a donor finished with the same key and inputs and matching its manifest is
    copied instead (files hard-linked where the file system allows; ``copy_finished``). The
    stage holds ``diffdef_jax.locks.dir_lock(directory)`` throughout: a concurrent run of the
    same stage raises ``locks.LockHeld`` naming the holder.
    """
    directory = Path(directory)
    with locks.dir_lock(directory, f"stage {name}"):  # a second run: LockHeld, at once
        marker = read_marker(directory)
        if not force and marker and marker.get("key") == key:
            if (verified is not None and str(directory) in verified
                    and verified[str(directory)] == manifest.marker_digest(marker)):
                digest = verified[str(directory)]  # checked earlier in this run
            else:
                digest = manifest.verify(name, directory, marker)
            changed = changed_inputs(marker, inputs, upstream_ran)
            if not changed:
                log(f"[{name}] reusing {directory} (key {key})")
                return StageResult(name, directory, key, True, marker.get("summary") or {},
                                   0.0, digest)
            log(f"{_changed(name, changed)}: recomputing it")
            force = True
        donor = None if force else _finished_donor(name, directory, key, donors, inputs)
        if donor is not None:
            src, dmarker = donor
            _clear(directory, name)
            copy_finished(src, directory, dmarker)
            log(f"[{name}] copied the finished stage {src} (same key {key} and inputs)")
            return StageResult(name, directory, key, True, dmarker.get("summary") or {}, 0.0,
                               manifest.marker_digest(dmarker))
        if force and directory.exists() and (marker or (directory / STARTED).exists()):
            shutil.rmtree(directory)
        _prepare(directory, key, log, name, inputs, upstream_ran)
        atomic.write_json(directory / STARTED, {"stage": name, "key": key, "started": _now(),
                                                "inputs": dict(inputs or {})})
        if config_text:
            atomic.write_text(directory / "stage_config.txt", config_text)
        log(f"[{name}] running -> {directory}")
        t0 = time.perf_counter()
        summary = dict(fn(directory) or {})
        seconds = time.perf_counter() - t0
        files = manifest.stage_files(directory)
        digest = manifest.files_digest(files)
        atomic.write_json(
            directory / MARKER,
            {"stage": name, "key": key, "finished": _now(), "seconds": seconds,
             "summary": summary, "inputs": dict(inputs or {}), "digest": digest,
             "files": files},
        )
        log(f"[{name}] done in {seconds:.1f} s")
        return StageResult(name, directory, key, False, summary, seconds, digest)


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def stage_state(directory: str | Path, key: str) -> str:
    """"finished", "unfinished" (started with this key), "stale" or "missing" (from the
    markers alone; :func:`check_stage` also verifies the files)."""
    directory = Path(directory)
    marker = read_marker(directory)
    if marker and marker.get("key") == key:
        return "finished"
    if (directory / STARTED).exists() and not marker:
        started = read_started(directory)
        return "unfinished" if started and started.get("key") == key else "stale"
    return "stale" if directory.exists() else "missing"


@dataclasses.dataclass(frozen=True)
class StageCheck:
    """A stage's state as :func:`check_stage` found it: ``state`` one of :func:`stage_state`'s,
    or "modified" (a file differs from the manifest: ``detail`` names it) or "outdated" (an
    upstream stage ran again since it finished: it runs again); ``digest`` of a finished or
    outdated stage's manifest."""

    state: str
    detail: str | None = None
    digest: str | None = None


def check_stage(name: str, directory: str | Path, key: str,
                inputs: Mapping[str, str | None] | None = None) -> StageCheck:
    """:func:`stage_state`, a finished stage's files verified against its manifest and its
    recorded inputs compared with ``inputs`` (the upstream stages' digests now)."""
    state = stage_state(directory, key)
    if state != "finished":
        return StageCheck(state)
    marker = read_marker(directory) or {}
    try:
        digest = manifest.verify(name, directory, marker)
    except manifest.StageModified as e:
        return StageCheck("modified", str(e))
    changed = changed_inputs(marker, inputs)
    if changed:
        why = [f"{u} ran again since this stage finished" if inputs[u] else
               f"{u} is not finished and intact now" for u in changed]
        return StageCheck("outdated", f"{'; '.join(why)}: it runs again", digest)
    return StageCheck("finished", None if manifest.has_manifest(marker) else
                      "no manifest (finished by an older version): its files are not checked",
                      digest)
