"""The CLI's documented failure cases (README "Reliability"; issue 15): each one is a single line
``diffdef CMD: error: ...`` on stderr and exit code 2 (130 for Ctrl-C), never a traceback, and
reported before anything expensive runs. In-process through ``cli.main(argv)`` (fail-fast paths,
tiny inputs), plus real processes for what only a process shows (library noise at exit, a lock
held by another process)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import jax
import numpy as np
import pytest
from flax import nnx

from diffdef_jax import cli, validate
from diffdef_jax.train import checkpoint

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT / "src"), str(ROOT / "tests")]),
           JAX_PLATFORMS="cpu")


#: jax's monitoring event for tracing one jitted function (``jax._src.dispatch``).
TRACE_EVENT = "/jax/core/compile/jaxpr_trace_duration"


def run_cli(argv, capsys, code=2, max_traces=1):
    """``cli.main(argv)``: the exit code is ``code`` and stderr one error line; returns it.

    It fails fast: the call traces at most ``max_traces`` jitted functions (counted by a
    ``jax.monitoring`` listener; building, training or sampling a model traces many), a count
    that does not depend on the machine's load as a wall-clock bound would."""
    capsys.readouterr()
    traces = []

    def listener(event, _secs, **_kw):
        if event == TRACE_EVENT:
            traces.append(event)

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        rc = cli.main([str(a) for a in argv])
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    out = capsys.readouterr()
    err = [ln for ln in out.err.splitlines() if ln.strip()]
    assert rc == code, (rc, out.err)
    errors = [ln for ln in err if ": error: " in ln or "interrupted" in ln]
    assert len(errors) == 1 and "Traceback" not in out.err, out.err
    assert len(traces) <= max_traces, f"traced {len(traces)} jitted functions before failing"
    return errors[0]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    a_file = d / "a_file"
    a_file.write_text("not a directory")
    cloud = d / "cloud.npy"
    np.save(cloud, np.random.default_rng(0).random((16, 3), np.float32))
    npy_bank = d / "bank.npy"
    np.save(npy_bank, np.zeros((2, 4), np.float32))
    (d / "a_dir").mkdir()
    return {"dir": d, "file": a_file, "cloud": cloud, "npy_bank": npy_bank,
            "a_dir": d / "a_dir"}


# ------------------------------------------------------------------ usage errors

@pytest.mark.parametrize("argv", [
    ["gen-demos", "--task", "folding", "--num", "2", "--out", "x"],  # not a choice
    ["train", "--workdir", "w"],  # --data or --synthetic required
    ["sample", "--checkpoint", "c", "--current", "a.npy", "--context", "b.npy", "--out", "o",
     "--num", "many"],  # not an int
    ["nosuchcommand"],
])
def test_usage_errors_are_one_line(argv, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(argv)
    err = capsys.readouterr().err
    assert e.value.code == 2 and len(err.strip().splitlines()) == 1, err
    assert ": error: " in err and "--help" in err


# ------------------------------------------------------------------ gin bindings

@pytest.mark.parametrize("cmd", ["train", "experiment", "gen-demos"])
def test_malformed_binding(cmd, files, capsys):
    argv = {"train": ["train", "--synthetic", "--workdir", files["dir"] / "w"],
            "experiment": ["experiment", "--exp", "retraction_tiny", "--preset", "tiny",
                           "--workdir", files["dir"] / "runs"],
            "gen-demos": ["gen-demos", "--task", "retraction", "--num", "1", "--out",
                          files["dir"] / "demos"]}[cmd]
    line = run_cli(argv + ["--gin_binding", "x = ("], capsys)
    assert "'x = ('" in line, line
    assert not (files["dir"] / "runs").exists() and not (files["dir"] / "demos").exists()


def test_wrongly_typed_binding(files, capsys):
    line = run_cli(["train", "--synthetic", "--workdir", files["dir"] / "w", "--gin_binding",
                    "train.steps = 'abc'"], capsys)
    assert "train.steps = 'abc': expected int, got str" in line, line


def test_unknown_configurable_and_missing_gin_file(files, capsys):
    run_cli(["gen-demos", "--task", "retraction", "--num", "1", "--out", files["dir"] / "d",
             "--gin_binding", "nosuch.thing = 1"], capsys)
    line = run_cli(["train", "--synthetic", "--workdir", files["dir"] / "w", "--gin_file",
                    files["dir"] / "nosuch.gin"], capsys)
    assert "nosuch.gin" in line


def test_experiment_only_setting_in_train_is_warned_about(files, capsys, monkeypatch):
    from diffdef_jax.commands import train as train_cmd

    monkeypatch.setattr(train_cmd, "train_goal_model", lambda *a, **k: None)  # no training
    capsys.readouterr()
    assert cli.main(["train", "--synthetic", "--num_examples", "2", "--num_points", "16",
                     "--workdir", str(files["dir"] / "w"), "--gin_binding",
                     "goal_training.steps = 5"]) == 0
    err = capsys.readouterr().err
    assert "warning: diffdef train does not use" in err and "goal_training.steps" in err
    assert "use --steps" in err


def test_unused_bindings_after_a_command(capsys):
    """Bound settings whose configurable never ran (gin's operative config) are named."""
    from diffdef_jax import config

    config.compose(None, preset=None, base=False,
                   bindings=["diffdef_jax.models.DefGoalNet.num_out_points = 8"])
    assert validate.unused_bindings() == ["DefGoalNet.num_out_points"]


# ------------------------------------------------------------------ output and input paths

def test_out_exists_as_a_file(files, capsys, monkeypatch):
    from diffdef_jax.data import demos

    def never(*a, **k):
        raise AssertionError("simulated before checking --out")

    monkeypatch.setattr(demos, "make_demos", never)
    f = files["file"]
    for argv in (["gen-demos", "--task", "retraction", "--num", "2", "--out", f],
                 ["gen-controller-data", "--task", "retraction", "--num", "2", "--out", f],
                 ["render", "--task", "retraction", "--out", f],
                 ["sample", "--checkpoint", files["dir"], "--current", files["cloud"],
                  "--context", files["cloud"], "--out", f],
                 ["train", "--synthetic", "--workdir", f]):
        line = run_cli(argv, capsys)
        assert f"{f}: exists and is not a directory" in line, line
    line = run_cli(["gen-demos", "--task", "retraction", "--num", "2", "--out", f / "sub"],
                   capsys)
    assert "is a file, not a directory" in line, line


def test_out_is_a_directory_where_a_file_is_expected(files, capsys):
    line = run_cli(["export", files["dir"], "--index", "0", "--out", files["a_dir"]], capsys)
    assert "is a directory; give a file name" in line, line


def test_sample_arguments(files, capsys):
    base = ["sample", "--checkpoint", files["dir"], "--current", files["cloud"], "--context",
            files["cloud"], "--out", files["dir"] / "goals"]
    assert "expected a .npz file" in run_cli(base + ["--latent_bank", files["npy_bank"]],
                                             capsys)
    assert "--eta (DDIM noise) must be >= 0" in run_cli(
        base + ["--sampler", "ddim", "--eta", "-0.5"], capsys)
    assert "--num_points must be >= 1" in run_cli(base + ["--num_points", "0"], capsys)
    assert "--num must be >= 1" in run_cli(base + ["--num", "0"], capsys)
    assert "model_config.json" in run_cli(base, capsys)  # not a training work directory


def test_latent_bank_npy_in_the_library(files):
    from diffdef_jax.sampling import check_latent_bank

    with pytest.raises(ValueError, match="a single array .*expected an .npz file"):
        check_latent_bank(files["npy_bank"], 4)
    np.savez(files["dir"] / "other.npz", a=np.zeros(2))
    with pytest.raises(ValueError, match=r"has \['a'\]"):
        check_latent_bank(files["dir"] / "other.npz", 4)


# ------------------------------------------------------------------ experiment: validated up front

@pytest.mark.parametrize("binding, message", [
    ("goal_training.steps = 0", "goal_training.steps = 0: expected a positive int"),
    ("goal_training.steps = {'packaging': 5}", "has no entry for task 'retraction'"),
    ("goal_training.steps = 'abc'", "goal_training.steps = 'abc': expected int | dict"),
    ("controller.steps = {'packaging': 5}", "controller.steps = {'packaging': 5}: has no "
     "entry for task 'retraction'"),
    ("controller.num_samples = 0", "controller.num_samples = 0: expected a positive int"),
    ("evaluation.goal_filter_threshold = 2.0", "evaluation.goal_filter_threshold = 2.0: "
     "expected a number in [0, 1]"),
    ("evaluation.sampler = 'euler'", "evaluation.sampler = 'euler': expected 'ddpm' or 'ddim'"),
    ("demos.num_test = -3", "demos.num_test = -3: expected a positive int"),
    ("controller.learning_rate = 0.0", "controller.learning_rate = 0.0: expected a positive"),
    ("evaluation.z_scale = -1.0", "evaluation.z_scale = -1.0: expected None or a finite"),
])
def test_experiment_rejects_bad_settings_before_the_first_stage(tmp_path, capsys, binding,
                                                                message):
    line = run_cli(["experiment", "--exp", "retraction_tiny", "--preset", "tiny", "--workdir",
                    tmp_path / "runs", "--gin_binding", binding], capsys)
    assert message in line, line
    assert not (tmp_path / "runs").exists()  # nothing was written, no stage ran


def test_sweep_validates_every_experiment_first(tmp_path, capsys):
    line = run_cli(["sweep", "--task", "retraction", "--preset", "tiny", "--workdir",
                    tmp_path / "runs", "--gin_binding", "evaluation.num_samples = 0"], capsys)
    assert "evaluation.num_samples = 0: expected a positive int" in line, line
    assert not (tmp_path / "runs").exists()


def test_experiment_output_paths_checked_up_front(files, tmp_path, capsys):
    line = run_cli(["experiment", "--exp", "retraction_tiny", "--preset", "tiny", "--workdir",
                    files["file"]], capsys)
    assert "--workdir" in line and "exists and is not a directory" in line, line
    runs = tmp_path / "runs"
    (runs / "retraction_tiny-tiny" / "eval").mkdir(parents=True)
    (runs / "retraction_tiny-tiny" / "eval" / "mine.txt").write_text("user data")
    line = run_cli(["experiment", "--exp", "retraction_tiny", "--preset", "tiny", "--workdir",
                    runs], capsys)
    assert "stage evaluate:" in line and "not a pipeline stage directory" in line, line
    assert not (runs / "data").exists()  # the demos stage did not run first


def test_experiment_run_directory_locked_by_another_process(tmp_path, capsys):
    runs = tmp_path / "runs"
    holder = subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent("""
            import sys, time
            from diffdef_jax import locks
            with locks.dir_lock(sys.argv[1], "experiment"):
                print("locked", flush=True)
                time.sleep(60)
        """), str(runs / "retraction_tiny-tiny")], stdout=subprocess.PIPE, text=True, env=ENV)
    try:
        assert holder.stdout.readline().strip() == "locked"
        line = run_cli(["experiment", "--exp", "retraction_tiny", "--preset", "tiny",
                        "--workdir", runs], capsys)
        assert f"is in use by pid {holder.pid}" in line, line
    finally:
        holder.kill()
        holder.wait()
    assert not (runs / "data").exists()


# ------------------------------------------------------------------ Ctrl-C and bugs

def test_ctrl_c_is_one_line_and_130(files, capsys, monkeypatch):
    from diffdef_jax.commands import train as train_cmd

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(train_cmd, "train_goal_model", interrupted)
    line = run_cli(["train", "--synthetic", "--num_examples", "2", "--workdir",
                    files["dir"] / "w"], capsys, code=130)
    assert "interrupted" in line and "resume" in line, line


def test_ctrl_c_inside_a_gc_callback_is_not_lost(files, capsys, monkeypatch):
    """Python drops an exception raised in a gc callback or ``__del__`` (JAX has a gc callback,
    and a real Ctrl-C of an experiment landed there and was lost): it is raised again."""
    from diffdef_jax.commands import train as train_cmd

    class Interrupted:
        def __del__(self):
            raise KeyboardInterrupt

    def command(*a, **k):
        Interrupted()  # collected at once: the KeyboardInterrupt is "unraisable"
        for _ in range(200):
            time.sleep(0.01)
        raise AssertionError("the Ctrl-C was lost")

    monkeypatch.setattr(train_cmd, "train_goal_model", command)
    # _thread.interrupt_main does nothing while SIGINT is ignored, as it is for a job started
    # in the background of a non-interactive shell (`make test &`): give Python its handler
    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        line = run_cli(["train", "--synthetic", "--num_examples", "2", "--workdir",
                        files["dir"] / "w"], capsys, code=130)
    finally:
        signal.signal(signal.SIGINT, old)
    assert "interrupted" in line


def test_unexpected_exceptions_keep_their_traceback(files, monkeypatch):
    from diffdef_jax.commands import train as train_cmd

    def bug(*a, **k):
        raise KeyError("a bug")

    monkeypatch.setattr(train_cmd, "train_goal_model", bug)
    with pytest.raises(KeyError, match="a bug"):
        cli.main(["train", "--synthetic", "--num_examples", "2", "--workdir",
                  str(files["dir"] / "w")])


def test_one_line_folds_multiline_messages():
    e = ValueError("bad value\n  In call to configurable 'train' (<function train at 0x7f>)")
    assert cli.one_line(e) == "bad value; In call to configurable 'train'"
    assert cli.one_line(FileNotFoundError(2, "No such file or directory", "/x")) == \
        "No such file or directory: /x"


# ------------------------------------------------------------------ corrupt checkpoints

class TinyNet(nnx.Module):
    def __init__(self, hidden: int = 4):
        self.config = {"hidden": hidden}
        self.l1 = nnx.Linear(3, hidden, rngs=nnx.Rngs(0))

    def __call__(self, x):
        return self.l1(x)


@pytest.fixture(scope="module")
def corrupt_ckpt(tmp_path_factory):
    """A training workdir whose checkpoint data was damaged *before* its digest was written
    (so only orbax's own read notices): the path to the noisiest failure orbax has."""
    from diffdef_jax.train.loop import train

    wd = tmp_path_factory.mktemp("ck") / "run"
    x = np.asarray(jax.random.normal(jax.random.key(0), (8, 3)))
    train(TinyNet(), lambda m, b, k: (jnp_mean(m(b["x"])), {}), {"x": x}, steps=1,
          batch_size=4, workdir=str(wd), progress=False, tensorboard=False)
    step = wd / "checkpoints" / "1"
    rng = np.random.default_rng(0)
    for p in (step / "default" / "d").iterdir():
        p.write_bytes(rng.bytes(50))
    checkpoint.write_digest(step)
    return wd


def jnp_mean(x):
    import jax.numpy as jnp

    return jnp.mean(x ** 2)


def test_corrupt_checkpoint_in_process(corrupt_ckpt, files, capsys):
    line = run_cli(["sample", "--checkpoint", corrupt_ckpt, "--current", files["cloud"],
                    "--context", files["cloud"], "--out", files["dir"] / "g"], capsys)
    assert "cannot restore checkpoint 1" in line, line


def test_no_library_noise_after_a_failed_checkpoint_read(corrupt_ckpt, files):
    """A real process: exactly one line on stderr (no asyncio "Event loop is closed")."""
    p = subprocess.run([sys.executable, "-m", "diffdef_jax.cli", "sample", "--checkpoint",
                        str(corrupt_ckpt), "--current", str(files["cloud"]), "--context",
                        str(files["cloud"]), "--out", str(files["dir"] / "g")],
                       capture_output=True, text=True, env=ENV, timeout=120)
    assert p.returncode == 2, p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "cannot restore checkpoint 1" in lines[0], p.stderr
