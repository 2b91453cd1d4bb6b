"""Demo generation end to end on the real simulator: schema, nesting, determinism, reuse, CLI."""

import gin
import jax
import numpy as np
import pytest

from diffdef_jax.cli import main as cli_main
from diffdef_jax.clouds import read_ply
from diffdef_jax.data import demos, store
from diffdef_jax.sim.observe import ObsConfig
from diffdef_jax.sim.tasks import retraction as retraction_task

SMALL = demos.DemoConfig(batch_size=8, obs=ObsConfig(num_points=64, context_points=32))


@pytest.fixture(scope="module")
def train_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("demos") / "train"
    demos.make_demos(d, "retraction", 3, seed=0, cfg=SMALL)
    return d


def test_train_dataset_contents(train_dir):
    arrays, m = store.read_dataset(train_dir)
    assert m.kind == "demos" and m.task == "retraction" and m.num_records == 3
    assert arrays["current"].shape == (3, 64, 3) and arrays["context"].shape == (3, 32, 3)
    assert arrays["goal"].shape == (3, 64, 3) and arrays["actions"].shape == (3, 3, 1, 6)
    np.testing.assert_array_equal(arrays["mode"], [0, 1, 0])
    np.testing.assert_array_equal(arrays["context_id"], [0, 0, 1])
    assert len(m.meta["context_param_names"]) == arrays["context_params"].shape[1]
    # both strategies of context 0 start from the same state, end in different goals
    np.testing.assert_array_equal(arrays["start_particles"][0], arrays["start_particles"][1])
    assert np.abs(arrays["goal"][0].mean(0) - arrays["goal"][1].mean(0)).max() > 5e-3
    # the goals really are past the target plane (mean of the goal cloud too)
    plane_y = retraction_task.TissueConfig().diameter / 2
    past = (arrays["goal_particles"][..., 1] < plane_y).mean(-1)
    assert np.all(past >= 0.99) and np.all(arrays["metric_past_plane"] >= 0.99)
    assert np.all(arrays["metric_tool_contact"] == 0)
    assert np.all(arrays["goal"][..., 1].mean(-1) < arrays["current"][..., 1].mean(-1))


def test_same_seed_byte_identical_and_reuse(train_dir, tmp_path):
    other = tmp_path / "again"
    demos.make_demos(other, "retraction", 3, seed=0, cfg=SMALL)
    names = sorted(p.name for p in train_dir.iterdir() if not p.name.startswith("."))
    assert names == sorted(p.name for p in other.iterdir() if not p.name.startswith("."))
    for n in names:
        assert (train_dir / n).read_bytes() == (other / n).read_bytes(), n
    log = []
    demos.make_demos(train_dir, "retraction", 3, seed=0, cfg=SMALL, log=log.append)
    assert log and log[0].startswith("reusing")


def test_smaller_dataset_is_a_prefix(train_dir, tmp_path):
    big, _ = store.read_dataset(train_dir)
    small, _ = demos.make_demos(tmp_path / "two", "retraction", 2, seed=0, cfg=SMALL)
    for k in small:
        np.testing.assert_array_equal(small[k], big[k][:2], err_msg=k)


def test_test_split_has_every_mode(train_dir, tmp_path):
    arrays, m = demos.make_demos(tmp_path / "test", "retraction", 2, split="test", seed=0,
                                 cfg=SMALL)
    assert m.kind == "demos_test" and arrays["goals"].shape == (2, 2, 64, 3)
    np.testing.assert_array_equal(arrays["modes"], [[0, 1], [0, 1]])
    assert np.all(arrays["mode_values"][:, 0] < 0) and np.all(arrays["mode_values"][:, 1] > 0)
    train, _ = store.read_dataset(train_dir)
    # test contexts come from another key stream: none equals a training context
    d = np.abs(arrays["context_params"][:, None] - train["context_params"][None]).max(-1)
    assert d.min() > 1e-4
    fp = (arrays["goal_particles"][..., 1] < retraction_task.TissueConfig().diameter / 2)
    assert fp.mean(-1).min() >= 0.99


def _cli(args, bindings):
    try:
        for b in bindings:
            args = args + ["--gin_binding", b]
        return cli_main(args)
    finally:
        gin.clear_config()


SMALL_BINDINGS = ["diffdef_jax.sim.observe.ObsConfig.num_points = 64",
                  "diffdef_jax.sim.observe.ObsConfig.context_points = 32",
                  "diffdef_jax.data.demos.DemoConfig.batch_size = 8"]


def test_gen_demos_cli_reuse_and_export(train_dir, tmp_path, capsys):
    """The CLI (same camera program as the fixture: no new compile), reuse, export, errors."""
    out = tmp_path / "cli"
    args = ["gen-demos", "--task", "retraction", "--num", "2", "--out", str(out), "--seed", "4"]
    assert _cli(args, SMALL_BINDINGS) == 0
    arrays, m = store.read_dataset(out)
    assert m.num_records == 2 and m.seed == 4 and "ObsConfig.num_points = 64" in m.config["gin"]
    capsys.readouterr()
    assert _cli(args + ["--no-progress"], SMALL_BINDINGS) == 0
    assert "reusing" in capsys.readouterr().err
    ply = tmp_path / "g.ply"
    assert cli_main(["export", str(out), "--index", "1", "--field", "goal", "--out", str(ply)]) == 0
    np.testing.assert_allclose(read_ply(ply), arrays["goal"][1], atol=1e-5)
    with pytest.raises(SystemExit):
        cli_main(["gen-demos", "--task", "folding", "--num", "2", "--out", str(tmp_path / "x")])
    capsys.readouterr()
    assert cli_main(["gen-demos", "--task", "retraction", "--num", "0",
                     "--out", str(tmp_path / "x"), "--no-progress"]) == 2
    assert "--num must be >= 1" in capsys.readouterr().err


@pytest.mark.slow
def test_gen_demos_cli_packaging_and_export(tmp_path, capsys):
    out = tmp_path / "pk"
    bindings = ["diffdef_jax.sim.observe.ObsConfig.num_points = 64",
                "diffdef_jax.sim.observe.ObsConfig.context_points = 32"]
    try:
        args = ["gen-demos", "--task", "packaging", "--num", "2", "--out", str(out),
                "--seed", "3", "--no-progress"]
        for b in bindings:
            args += ["--gin_binding", b]
        assert cli_main(args) == 0
    finally:
        gin.clear_config()
    arrays, m = store.read_dataset(out)
    assert m.kind == "demos" and m.task == "packaging" and m.num_records == 2
    assert arrays["goal"].shape == (2, 64, 3) and np.all(arrays["metric_coverage"] >= 0.99)
    assert np.all(np.abs(arrays["mode_value"]) <= np.pi / 2 + 1e-6)
    ply = tmp_path / "g.ply"
    assert cli_main(["export", str(out), "--index", "1", "--field", "goal", "--out", str(ply)]) == 0
    np.testing.assert_allclose(read_ply(ply), arrays["goal"][1], atol=1e-5)
    capsys.readouterr()
    with pytest.raises(SystemExit):
        cli_main(["gen-demos", "--task", "folding", "--num", "2", "--out", str(tmp_path / "x")])
    assert cli_main(["gen-demos", "--task", "packaging", "--num", "0",
                     "--out", str(tmp_path / "x"), "--no-progress"]) == 2
    assert "--num must be >= 1" in capsys.readouterr().err


def test_packaging_test_split_yaws_from_the_seed():
    """Packaging test contexts store the goal of each of the NUM_GOALS demonstrated yaws; the
    yaws come from the context keys: the same seed gives the same yaws, another seed others."""
    from diffdef_jax.sim import tasks
    from diffdef_jax.sim.tasks import packaging as pk

    task = tasks.get("packaging")
    a, meta = demos.generate_demos("packaging", 2, split="test", seed=4, cfg=SMALL)
    b, _ = demos.generate_demos("packaging", 2, split="test", seed=4, cfg=SMALL)
    c, _ = demos.generate_demos("packaging", 2, split="test", seed=5, cfg=SMALL)
    assert a["goals"].shape == (2, pk.NUM_GOALS, 64, 3) and meta["counts"]["strategies"] == 4
    np.testing.assert_array_equal(a["mode_values"], b["mode_values"])
    np.testing.assert_array_equal(a["goals"], b["goals"])
    assert not np.allclose(a["mode_values"], c["mode_values"])
    ctx = task.context_from_vector(a["context_params"])
    want = pk.wrap_half_turn(np.asarray(ctx.box_yaw, np.float64)[:, None] +
                             np.asarray(ctx.goal_yaw, np.float64))
    np.testing.assert_allclose(a["mode_values"], want, atol=1e-5)
    assert np.all(a["metric_coverage"] >= 0.99)


def test_context_sampler_follows_the_gin_configuration():
    """The cached jitted context sampler is traced per gin configuration: contexts drawn after
    a binding of the context ranges come from the new ranges, not from the ranges of the first
    trace (which ``sample_context`` bakes in)."""
    task = retraction_task.TASK
    keys = jax.random.split(jax.random.key(0), 4)
    a0 = np.asarray(demos.sample_contexts(task, keys, 4).pull_yaw)
    gin.parse_config("diffdef_jax.sim.tasks.retraction.RetractionRanges.angle = (1.0, 1.01)")
    try:
        c = demos.sample_contexts(task, keys, 4)
        half = np.abs(np.asarray(c.pull_yaw[:, 1] - c.pull_yaw[:, 0])) / 2
        assert np.all((half > 0.999) & (half < 1.011)), half
        assert not np.allclose(np.asarray(c.pull_yaw), a0)
    finally:
        gin.clear_config()
    np.testing.assert_array_equal(np.asarray(demos.sample_contexts(task, keys, 4).pull_yaw), a0)
