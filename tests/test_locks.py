"""Directory locks (diffdef_jax.locks) between real processes: a live holder makes a second run
fail at once naming it (or wait, with DIFFDEF_LOCK_WAIT), a holder killed with SIGKILL leaves a
stale lock that is taken over, and experiment stages / training workdirs are locked."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from diffdef_jax import experiment as pipeline
from diffdef_jax import locks

SRC = str(Path(__file__).resolve().parents[1] / "src")
HOLDER = textwrap.dedent("""
    import sys, time
    from diffdef_jax import locks
    with locks.dir_lock(sys.argv[1], "stage demo"):
        print("locked", flush=True)
        time.sleep(float(sys.argv[2]))
    print("released", flush=True)
""")


def _holder(directory, seconds: float) -> subprocess.Popen:
    """A second process holding the lock of ``directory`` for ``seconds``."""
    env = dict(os.environ, PYTHONPATH=SRC + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.Popen([sys.executable, "-c", HOLDER, str(directory), str(seconds)],
                         stdout=subprocess.PIPE, text=True, env=env)
    assert p.stdout.readline().strip() == "locked"
    return p


def test_live_holder_fails_at_once_then_a_killed_holder_is_taken_over(tmp_path, capsys):
    d = tmp_path / "stage"
    p = _holder(d, 60)
    try:
        info = locks.holder(d)
        assert info["pid"] == p.pid and info["host"] == socket.gethostname()
        t0 = time.perf_counter()
        with pytest.raises(locks.LockHeld) as e:
            with locks.dir_lock(d, "stage demo"):
                pass
        assert time.perf_counter() - t0 < 1.0  # at once, no waiting by default
        msg = str(e.value)
        assert "\n" not in msg and f"pid {p.pid} on host {socket.gethostname()}" in msg, msg
        assert "stage demo" in msg and str(d) in msg and "-c" in msg, msg  # names the command
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait()
    capsys.readouterr()
    with locks.dir_lock(d, "stage demo"):  # the kernel dropped the dead holder's flock
        assert locks.holder(d)["pid"] == os.getpid()  # ours now
        err = capsys.readouterr().err
        assert f"taking over the stale lock of pid {p.pid}" in err, err
    assert locks.holder(d) is None
    assert locks.lock_path(d).read_text() == ""  # emptied on release, never deleted


def test_waiting_for_a_live_holder(tmp_path, monkeypatch):
    d = tmp_path / "workdir"
    p = _holder(d, 1.0)
    try:
        with pytest.raises(locks.LockHeld, match=r"after waiting 0\.3 s"):
            with locks.dir_lock(d, wait=0.3):
                pass
        monkeypatch.setenv(locks.WAIT_ENV, "30")
        t0 = time.perf_counter()
        with locks.dir_lock(d):  # DIFFDEF_LOCK_WAIT: waits for the holder to release it
            assert time.perf_counter() - t0 > 0.2
        assert p.wait(timeout=30) == 0 and "released" in p.stdout.read()
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    monkeypatch.setenv(locks.WAIT_ENV, "soon")
    with pytest.raises(ValueError, match="DIFFDEF_LOCK_WAIT"):
        with locks.dir_lock(d):
            pass


def test_reentrant_within_a_process(tmp_path):
    d = tmp_path / "x"
    with locks.dir_lock(d):
        with locks.dir_lock(d):  # e.g. a stage that trains in its own directory
            pass
        assert locks.holder(d)["pid"] == os.getpid()  # still held by us
        p = subprocess.run([sys.executable, "-c", HOLDER, str(d), "0"], capture_output=True,
                           text=True, env=dict(os.environ, PYTHONPATH=SRC))
        assert p.returncode == 1 and "LockHeld" in p.stderr and f"pid {os.getpid()}" in p.stderr
    assert locks.holder(d) is None


def test_concurrent_stage_and_training_workdir_are_locked(tmp_path):
    """A stage directory (and a training workdir) held by another process: run_stage / train
    fail at once with LockHeld, before touching the directory; once released, they run."""
    d = tmp_path / "runs" / "exp" / "goal_model"
    p = _holder(d, 60)
    ran = []
    try:
        with pytest.raises(locks.LockHeld, match=rf"stage goal_model: .* pid {p.pid}"):
            pipeline.run_stage("goal_model", d, "k1", lambda out: ran.append(out),
                               log=lambda s: None)
        assert not ran and not d.exists()
        from flax import nnx

        from diffdef_jax.train.loop import train

        with pytest.raises(locks.LockHeld, match=rf"training workdir: .* pid {p.pid}"):
            train(nnx.Linear(1, 1, rngs=nnx.Rngs(0)), None, {"x": [[0.0]]}, steps=1,
                  batch_size=1, workdir=str(d), progress=False)
    finally:
        p.kill()
        p.wait()
    r = pipeline.run_stage("goal_model", d, "k1", lambda out: {"ok": 1}, log=lambda s: None)
    assert not r.reused and r.summary == {"ok": 1}


@pytest.mark.slow
def test_two_identical_experiments_then_ctrl_c_and_resume(tmp_path):
    """Real processes: while one ``diffdef experiment`` runs, an identical second one exits at
    once with one line naming it (exit 2); Ctrl-C of the first mid-training prints one line
    (exit 130) and leaves it resumable: the same command then finishes (exit 0)."""
    env = dict(os.environ, PYTHONPATH=SRC, JAX_PLATFORMS="cpu", PYTHONUNBUFFERED="1")
    argv = [sys.executable, "-m", "diffdef_jax.cli", "experiment", "--exp", "retraction_tiny",
            "--preset", "tiny", "--workdir", str(tmp_path / "runs"), "--gin_binding",
            "goal_training.steps = 400", "--gin_binding", "goal_training.checkpoint_every = 50"]
    first = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             env=env)
    try:
        for line in first.stdout:  # wait until it trains the goal model
            if line.startswith("[goal_model] training"):
                break
        t0 = time.perf_counter()
        second = subprocess.run(argv, capture_output=True, text=True, env=env, timeout=300)
        assert second.returncode == 2, second.stderr
        err = [ln for ln in second.stderr.splitlines() if ln.strip()]
        assert len(err) == 1 and f"is in use by pid {first.pid}" in err[0], second.stderr
        assert time.perf_counter() - t0 < 60  # only the imports and the composition
        ckpt = tmp_path / "runs" / "retraction_tiny-tiny" / "goal_model" / "ckpt" / "checkpoints"
        deadline = time.monotonic() + 300
        while not (ckpt.is_dir() and any(p.name.isdigit() for p in ckpt.iterdir())):
            assert time.monotonic() < deadline and first.poll() is None
            time.sleep(0.2)
        first.send_signal(signal.SIGINT)
        _, stderr = first.communicate(timeout=300)
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()
    assert first.returncode == 130, stderr
    last = [ln for ln in stderr.splitlines() if ln.strip()][-1]
    assert "interrupted" in last and "Traceback" not in stderr, stderr
    again = subprocess.run(argv, capture_output=True, text=True, env=env, timeout=900)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "[goal_model] resuming unfinished stage" in again.stdout
    assert (tmp_path / "runs" / "retraction_tiny-tiny" / "report" / "summary.json").is_file()
