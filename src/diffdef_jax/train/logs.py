"""Metric logs: JSON lines (one record per logged step) and TensorBoard event files.

TensorBoard files are written by ``tensorboardX`` (no tensorflow); ``tensorboard --logdir`` and
TensorBoard's ``EventAccumulator`` read them (tests/test_train.py reads them back that way).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from diffdef_jax.atomic import write_text


class JsonlLogger:
    """Append-only ``metrics.jsonl``: each line is written whole and flushed (and fsynced)."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)

    def log(self, record: dict) -> None:
        line = json.dumps(record, sort_keys=True, default=float) + "\n"
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(line)
            f.flush()
            os.fsync(f.fileno())

    def read(self) -> list[dict]:
        if not self.path.exists():
            return []
        out = []
        for line in self.path.read_text(encoding="utf-8").splitlines():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:  # a torn last line from a crash: drop it
                continue
        return out

    def truncate_after(self, step: int) -> None:
        """Drop records with ``step > step`` (logged after the checkpoint a run resumes from),
        so a resumed run neither repeats nor loses a step in the log. Atomic rewrite."""
        if not self.path.exists():
            return
        keep = [r for r in self.read() if int(r.get("step", 0)) <= step]
        text = "".join(json.dumps(r, sort_keys=True, default=float) + "\n" for r in keep)
        if text != self.path.read_text(encoding="utf-8"):
            write_text(self.path, text)


class EventWriter:
    """Scalars to a TensorBoard event file in ``logdir`` (``tensorboardX.SummaryWriter``; one
    new ``events.out.tfevents.*`` file per run), flushed after every call so a crash loses at
    most the current step."""

    def __init__(self, logdir: str | os.PathLike):
        from tensorboardX import SummaryWriter  # lazy: only when a workdir is logged

        self.logdir = Path(logdir)
        self.logdir.mkdir(parents=True, exist_ok=True)
        self._w = SummaryWriter(logdir=str(self.logdir))
        self._closed = False

    def scalars(self, step: int, values: dict) -> None:
        for tag, v in values.items():
            self._w.add_scalar(tag, float(v), global_step=int(step))
        self._w.flush()

    def close(self) -> None:
        if not self._closed:
            self._w.close()
            self._closed = True
