"""Time budget: training stops at the deadline with a checkpoint, and a second run resumes to
the same result as an uninterrupted one (``train.loop.time_budget``, ``diffdef experiment
--time_limit``). The clock is replaced by a counter (one tick per reading), so where the stop
falls does not depend on the machine's speed."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from diffdef_jax.train import loop


class Ticks:
    """A clock that advances one second per reading."""

    def __init__(self):
        self.t = 0.0

    def __call__(self):
        self.t += 1.0
        return self.t


def _tiny_problem():
    from diffdef_jax.models.diffdef import DiffDef, diffdef_loss
    from diffdef_jax.synthetic import training_arrays, two_mode_dataset

    data = training_arrays(two_mode_dataset(jax.random.key(0), 16, 32, 16))
    make = lambda: DiffDef(zdim=4, goal_widths=(8, 8), head_widths=(8,), enc_widths=(8,),
                           cond_dim=8, net_widths=(8,), num_steps=10)
    return make, diffdef_loss, data


def _params(model):
    from flax import nnx

    return [np.asarray(x) for x in jax.tree.leaves(nnx.state(model, nnx.Param))]


def test_budget_nesting_and_check():
    assert not loop.deadline_passed()
    with loop.time_budget(1e6):
        assert not loop.deadline_passed()
        with loop.time_budget(0.0):
            assert loop.deadline_passed()
            with pytest.raises(loop.TimeLimitReached, match="run again to resume"):
                loop.check_deadline("here")
        loop.check_deadline("outer")  # the inner deadline is gone again
    with pytest.raises(ValueError):
        with loop.time_budget(-1):
            pass


def test_train_stops_at_deadline_and_resumes_exactly(tmp_path, monkeypatch):
    make, loss, data = _tiny_problem()
    kw = dict(steps=10, batch_size=4, checkpoint_every=100, log_every=1, progress=False,
              tensorboard=False)
    full = loop.train(make(), loss, data, workdir=str(tmp_path / "full"), **kw)

    monkeypatch.setattr(loop, "clock", Ticks())
    with loop.time_budget(4.0):  # set at tick 1, deadline 5: steps read ticks 2, 3, ...
        with pytest.raises(loop.TimeLimitReached) as e:
            loop.train(make(), loss, data, workdir=str(tmp_path / "chunked"), **kw)
    assert e.value.step == 4 and e.value.steps == 10
    from diffdef_jax.train.checkpoint import Checkpointer

    ck = Checkpointer(tmp_path / "chunked", create=False)
    assert ck.latest_step() == 4  # saved at the stop, not only every checkpoint_every
    ck.close()
    resumed = loop.train(make(), loss, data, workdir=str(tmp_path / "chunked"), **kw)
    for a, b in zip(_params(full), _params(resumed), strict=True):
        np.testing.assert_array_equal(a, b)
    lines = lambda d: [json.loads(x)["loss"]
                       for x in (tmp_path / d / "metrics.jsonl").read_text().splitlines()]
    assert lines("full") == lines("chunked")  # one entry per step, same losses


@pytest.mark.slow
def test_experiment_time_limit_chunks_and_resumes(tmp_path, monkeypatch, capsys):
    """``diffdef experiment --preset tiny --time_limit``: the first run stops inside the
    goal-model training (exit 3, stage unfinished, a checkpoint), the second finishes with the
    metrics of an uninterrupted run (which shares the demos and controller stages)."""
    from diffdef_jax import cli, experiment
    from diffdef_jax.commands.experiment import EXIT_TIME_LIMIT, STAGE_WALLS

    runs = tmp_path / "runs"
    base = ["experiment", "--exp", "retraction_tiny", "--preset", "tiny", "--workdir",
            str(runs), "--gin_binding", "goal_training.steps = 12"]
    assert cli.main([*base, "--name", "full"]) == 0
    capsys.readouterr()

    monkeypatch.setattr(loop, "clock", Ticks())
    # 6 ticks: budget start, the goal_model stage's check, then training steps until tick 7
    rc = cli.main([*base, "--name", "chunked", "--time_limit", str(6 / 60)])
    out = capsys.readouterr().out
    assert rc == EXIT_TIME_LIMIT, out
    assert "time limit reached; run again to resume" in out
    st = experiment.stage_status("retraction_tiny", "tiny", ["goal_training.steps = 12"], runs,
                               name="chunked")
    assert st["goal_model"]["state"] == "unfinished" and st["evaluate"]["state"] == "missing"
    assert st["controller"]["state"] == "finished"  # shared with the first run
    ckpts = runs / "chunked" / "goal_model" / "ckpt" / "checkpoints"
    steps = sorted(int(p.name) for p in ckpts.iterdir() if p.name.isdigit())
    assert steps and 0 < steps[-1] < 12
    walls = [json.loads(x) for x in (runs / "chunked" / STAGE_WALLS).read_text().splitlines()]
    assert [w["status"] for w in walls] == ["stopped"] and walls[0]["stage"] == "goal_model"

    monkeypatch.setattr(loop, "clock", __import__("time").monotonic)
    assert cli.main([*base, "--name", "chunked", "--time_limit", "30"]) == 0
    out = capsys.readouterr().out
    assert "resuming unfinished stage" in out
    doc = lambda n: json.loads((runs / n / "report" / "summary.json").read_text())["metrics"]
    assert json.dumps(doc("full"), sort_keys=True) == json.dumps(doc("chunked"), sort_keys=True)
    walls = [json.loads(x) for x in (runs / "chunked" / STAGE_WALLS).read_text().splitlines()]
    assert [w["stage"] for w in walls] == ["goal_model", "goal_model", "evaluate", "report"]
    assert [w["status"] for w in walls] == ["stopped", "finished", "finished", "finished"]

    # the finished experiment packs into one archive: report, per-trial arrays, parameters
    import tarfile

    assert cli.main(["pack", "--exp", "retraction_tiny", "--preset", "tiny", "--workdir",
                     str(runs), "--name", "chunked", "--gin_binding", "goal_training.steps = 12",
                     "--out", str(tmp_path / "packed")]) == 0
    (arc,) = (tmp_path / "packed").iterdir()
    assert arc.name == "chunked.tar.gz" and arc.stat().st_size < 16 * 2**20
    with tarfile.open(arc) as tar:
        names = set(tar.getnames())
        with np.load(tar.extractfile("chunked/goal_model/params.npz")) as params:
            assert params.files and not any("opt" in k for k in params.files)
    assert {"chunked/report/summary.json", "chunked/eval/results.npz",
            "chunked/stage_walls.jsonl", "chunked/stages/goal_model.json"} <= names
    # an unfinished experiment is refused with a message (exit 2)
    assert cli.main(["pack", "--exp", "retraction_tiny", "--preset", "tiny", "--workdir",
                     str(runs), "--name", "nothing", "--out", str(tmp_path / "p2")]) == 2
