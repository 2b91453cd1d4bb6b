"""Work-directory files recorded in a training checkpoint's digest (the part of
``diffdef_jax.train.checkpoint`` that needs neither orbax nor a model, so that the model code
writing and reading such files -- the latent prior -- can use it).

A step's digest ``W/checkpoints/<step>/sha256sums.json`` lists the step's own files (verified by
``train.checkpoint.verify_step``) and, under ``workdir_files``, ``{name: {"size", "sha256"}}`` of
files beside ``checkpoints/`` that belong to the step: ``model_config.json`` (recorded by every
save) and a file written after the last save with :func:`seal_file` (``latent_prior.npz``, fitted
to the final model). :func:`verify_workdir_files` / :func:`check_sealed` check them before they
are used; a mismatch is a one-line :class:`CheckpointCorrupt` naming the file. A digest written
before these records existed has no ``workdir_files``: nothing is checked for it.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from diffdef_jax.atomic import sha256_file, write_json

CKPT_DIR = "checkpoints"
DIGEST = "sha256sums.json"
#: Digest key: ``{name: {"size", "sha256"}}`` of files of the work directory (beside
#: ``checkpoints/``) that belong to the step.
WORKDIR_FILES = "workdir_files"


class CheckpointCorrupt(ValueError):
    """A checkpoint step whose files do not match its digest (or that has no usable digest)."""


def file_entry(path: str | os.PathLike) -> dict:
    """``{"size", "sha256"}`` of a file, as a digest records it."""
    path = Path(path)
    return {"size": path.stat().st_size, "sha256": sha256_file(path)}


def saved_steps(workdir: str | os.PathLike) -> list[int]:
    """The step numbers under ``<workdir>/checkpoints`` (ascending; no orbax, nothing read)."""
    d = Path(workdir) / CKPT_DIR
    if not d.is_dir():
        return []
    return sorted(int(p.name) for p in d.iterdir() if p.is_dir() and p.name.isdigit())


def _read_digest(step_dir: Path) -> dict | None:
    """The digest of a step, or None when it is missing or unreadable
    (``train.checkpoint.verify_step`` reports those)."""
    try:
        digest = json.loads((step_dir / DIGEST).read_text())
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    return digest if isinstance(digest, dict) else None


def _check_entry(workdir: Path, name: str, entry, step) -> None:
    path = workdir / name
    where = f"training workdir {workdir}: {name}"
    try:
        size, sha = int(entry["size"]), str(entry["sha256"])
    except (KeyError, TypeError, ValueError):
        raise CheckpointCorrupt(f"checkpoint {workdir / CKPT_DIR / str(step)}: {DIGEST} is "
                                "unreadable or corrupt (workdir_files)") from None
    if not path.is_file():
        raise CheckpointCorrupt(f"{where} is missing (recorded in the digest of checkpoint "
                                f"{step})")
    actual = path.stat().st_size
    if actual != size or sha256_file(path) != sha:
        how = f"{actual} bytes, saved {size}" if actual != size else "its SHA-256 differs"
        raise CheckpointCorrupt(
            f"{where} does not match the digest of checkpoint {step} ({how}: changed after it "
            "was saved); restore the file, or train again in a new workdir")


def verify_workdir_files(workdir: str | os.PathLike, step: int) -> list[str]:
    """Check the work-directory files recorded in the digest of ``step`` (size and SHA-256);
    returns their names ([] for a digest that records none: written before files were
    recorded). :class:`CheckpointCorrupt` naming the file on a mismatch."""
    workdir = Path(workdir)
    digest = _read_digest(workdir / CKPT_DIR / str(int(step)))
    recorded = (digest or {}).get(WORKDIR_FILES)
    if not isinstance(recorded, dict):
        return []
    for name, entry in sorted(recorded.items()):
        _check_entry(workdir, str(name), entry, step)
    return sorted(recorded)


def seal_file(workdir: str | os.PathLike, name: str) -> int | None:
    """Record ``<workdir>/<name>`` (written after the last save, e.g. the latent prior fitted
    to the final model) in the digest of the newest step; returns that step (None, and nothing
    written, without a step with a readable digest)."""
    workdir = Path(workdir)
    steps = saved_steps(workdir)
    if not steps:
        return None
    step_dir = workdir / CKPT_DIR / str(steps[-1])
    digest = _read_digest(step_dir)
    if digest is None:
        return None
    recorded = dict(digest.get(WORKDIR_FILES) or {})
    recorded[name] = file_entry(workdir / name)
    digest[WORKDIR_FILES] = dict(sorted(recorded.items()))
    write_json(step_dir / DIGEST, digest)
    return steps[-1]


def is_sealed(workdir: str | os.PathLike, name: str) -> bool:
    """True when the digest of the newest step records ``<workdir>/<name>`` and it matches."""
    workdir = Path(workdir)
    steps = saved_steps(workdir)
    if not steps:
        return False
    recorded = (_read_digest(workdir / CKPT_DIR / str(steps[-1])) or {}).get(WORKDIR_FILES)
    if not isinstance(recorded, dict) or name not in recorded:
        return False
    try:
        _check_entry(workdir, name, recorded[name], steps[-1])
    except CheckpointCorrupt:
        return False
    return True


def check_sealed(workdir: str | os.PathLike, name: str) -> None:
    """Before ``<workdir>/<name>`` is read: it must match its record in the digest of the newest
    step. :class:`CheckpointCorrupt` when it changed, or when the newest step records work
    directory files but not this one (it was written for an older step: training went on and
    did not finish, so it does not belong to the newest model). Nothing is checked without
    checkpoints or for a newest digest that records no work directory files (written before
    files were recorded)."""
    workdir = Path(workdir)
    steps = saved_steps(workdir)
    if not steps:
        return
    digest = _read_digest(workdir / CKPT_DIR / str(steps[-1]))
    recorded = (digest or {}).get(WORKDIR_FILES)
    if not isinstance(recorded, dict):
        return
    if name in recorded:
        _check_entry(workdir, name, recorded[name], steps[-1])
        return
    older = [s for s in steps[:-1]
             if name in ((_read_digest(workdir / CKPT_DIR / str(s)) or {}).get(WORKDIR_FILES)
                         or {})]
    whose = f"belongs to checkpoint {older[-1]}" if older else "belongs to an older checkpoint"
    raise CheckpointCorrupt(
        f"training workdir {workdir}: {name} {whose}, not to the newest checkpoint {steps[-1]} "
        "(training went on and did not finish): run the training again to finish it")
