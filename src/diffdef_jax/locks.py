"""Exclusive locks on output directories (an experiment's run directory, each stage directory,
each training workdir), so that two runs never write the same outputs at once.

The lock of directory ``D`` is the file ``D.parent / ".D.lock"`` -- beside ``D``, not in it,
because a stage may clear its directory -- held with ``fcntl.flock`` and holding JSON with the
holder's pid, host, command and start time. Semantics:

* **A live holder**: the second run fails at once with :class:`LockHeld`, a one-line message
  naming the directory and the holder (the CLI prints it and exits with code 2). Set
  ``DIFFDEF_LOCK_WAIT=SECONDS`` (or ``inf``) to wait for the holder instead (polling every
  0.2 s); the wait then ends in the same error if the lock is still held.
* **A dead holder** (killed, crashed, power cut): the kernel released its ``flock`` when the
  process ended, so the lock is taken over at once; the holder's record left in the file is
  named in a note on stderr ("taking over the stale lock of pid P on H").
* Locks are re-entrant within a process (a stage that trains in its own directory locks both
  the stage and the workdir; the same directory locked twice by one process is one lock).
* On release the file is emptied, never deleted (deleting would let a waiting process lock an
  unlinked file while a third creates a new one); an empty lock file is free.

``flock`` is advisory and local-host: on a network file system without lock support two hosts
are not excluded from each other (the file still names the holder).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import math
import os
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

#: Environment variable: seconds to wait for a held lock (default 0: fail at once; "inf").
WAIT_ENV = "DIFFDEF_LOCK_WAIT"
POLL_S = 0.2

_HELD: dict[str, int] = {}  # lock file -> re-entrancy depth in this process
_GUARD = threading.Lock()


class LockHeld(RuntimeError):
    """Another live process holds the lock of a directory (one-line message naming it)."""


def lock_path(directory: str | os.PathLike) -> Path:
    """The lock file of ``directory``: ``.NAME.lock`` beside it."""
    d = Path(directory).absolute()
    return d.parent / f".{d.name}.lock"


def _wait_default() -> float:
    raw = os.environ.get(WAIT_ENV, "").strip()
    if not raw:
        return 0.0
    try:
        value = float(raw)
    except ValueError:
        raise ValueError(f"{WAIT_ENV}={raw!r}: expected a number of seconds or 'inf'") from None
    if math.isnan(value) or value < 0:
        raise ValueError(f"{WAIT_ENV}={raw!r}: must be >= 0")
    return value


def _read_holder(fd: int) -> dict | None:
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        raw = os.read(fd, 65536).decode("utf-8", "replace").strip()
    except OSError:
        return None
    if not raw:
        return None
    try:
        info = json.loads(raw)
        return info if isinstance(info, dict) else {"raw": raw[:200]}
    except json.JSONDecodeError:
        return {"raw": raw[:200]}


def describe(info: dict | None) -> str:
    """``pid P on host H since T (COMMAND)`` from a lock record."""
    if not info:
        return "another process (no record)"
    if "raw" in info:
        return f"another process ({info['raw']!r})"
    cmd = str(info.get("command", ""))
    cmd = cmd if len(cmd) <= 160 else cmd[:157] + "..."
    return (f"pid {info.get('pid', '?')} on host {info.get('host', '?')} since "
            f"{info.get('since', '?')} ({cmd})")


def _record() -> dict:
    return {
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "command": " ".join([Path(sys.argv[0]).name if sys.argv else "python", *sys.argv[1:]]),
        "since": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


@contextlib.contextmanager
def dir_lock(
    directory: str | os.PathLike,
    what: str = "directory",
    *,
    wait: float | None = None,
    log: Callable[[str], None] | None = None,
) -> Iterator[Path]:
    """Hold the exclusive lock of ``directory`` for the ``with`` block; yield the lock file.

    ``what`` names the directory in messages (e.g. ``"stage goal_model"``). ``wait``: seconds
    to wait for a live holder (default ``$DIFFDEF_LOCK_WAIT`` or 0). Raises :class:`LockHeld`.
    """
    path = lock_path(directory)
    key = str(path)
    with _GUARD:
        if key in _HELD:
            _HELD[key] += 1
            reentrant = True
        else:
            reentrant = False
    if reentrant:
        try:
            yield path
        finally:
            with _GUARD:
                _HELD[key] -= 1
        return
    wait = _wait_default() if wait is None else float(wait)
    note = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
    try:
        deadline = time.monotonic() + wait
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    waited = f" after waiting {wait:g} s" if wait > 0 else ""
                    raise LockHeld(
                        f"{what}: {Path(directory)} is in use by {describe(_read_holder(fd))}"
                        f"{waited}; wait for that run to end (or set {WAIT_ENV}=SECONDS to "
                        "wait), or use another output directory") from None
                time.sleep(POLL_S)
        stale = _read_holder(fd)
        if stale:
            note(f"note: {what}: taking over the stale lock of {describe(stale)}: that process "
                 "ended without releasing it")
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(_record()) + "\n").encode(), 0)
        with _GUARD:
            _HELD[key] = 1
        try:
            yield path
        finally:
            with _GUARD:
                _HELD.pop(key, None)
            with contextlib.suppress(OSError):
                os.ftruncate(fd, 0)
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


def holder(directory: str | os.PathLike) -> dict | None:
    """The record of the live holder of ``directory``'s lock, or None when it is free."""
    path = lock_path(directory)
    if not path.exists():
        return None
    fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return _read_holder(fd) or {}
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)
