"""Controller data -> DeformerNet training -> closed-loop servo (C backend), on a tiny setup.

One module-scoped chain (data, then a tiny trained controller) is shared by every test:
random-action data of the default 6x6x2 tissue with 64-point clouds, a small DeformerNet
trained for a few hundred steps, the servo with the TRAINED controller (not an oracle).
"""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from diffdef_jax.data import controller as C
from diffdef_jax.data import store
from diffdef_jax.eval import servo as S
from diffdef_jax.sim import build_scene, tasks
from diffdef_jax.sim.backends import Simulator
from diffdef_jax.sim.observe import ObsConfig, observe_batch
from diffdef_jax.sim.tasks import retraction
from diffdef_jax.train import controller as TC

TASK = "retraction"
OBS = ObsConfig(num_points=64, subdiv=2)
CFG = C.ControllerDataConfig(batch_size=64, max_rotation_deg=15.0, pre_max_rotation_deg=0.0,
                             substeps=3, obs=OBS)
NUM, NUM_TRAIN, STEPS = 384, 320, 700
TINY = dict(hidden=(64, 32), num_points=(32, 8), num_neighbors=(8, 8), mlps=((16,), (32,)),
            global_mlp=(64,), translation_gain=10.0)


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("cdata") / "data"
    C.build_controller_dataset(TASK, d, num_samples=NUM, seed=0, cfg=CFG, progress=False)
    return d


@pytest.fixture(scope="module")
def arrays(data_dir):
    return store.read_dataset(data_dir)


@pytest.fixture(scope="module")
def trained(data_dir, tmp_path_factory):
    wd = tmp_path_factory.mktemp("cctl") / "ckpt"
    model = TC.train_controller(TASK, data_dir, wd, steps=STEPS, batch_size=32,
                                learning_rate=2e-3, model_kwargs=TINY, progress=False,
                                indices=np.arange(NUM_TRAIN), checkpoint_every=STEPS)
    return model, wd


def test_dataset_schema_and_recipe(arrays):
    a, man = arrays
    assert man.kind == "controller" and man.task == TASK and man.num_records == NUM
    assert a["current"].shape == (NUM, 64, 3) and a["goal"].shape == (NUM, 64, 3)
    assert a["action"].shape == (NUM, 1, 6) and a["grasp_points"].shape == (NUM, 1, 3)
    assert all(np.isfinite(v).all() for v in a.values())
    ext = C.object_extent(build_scene(TASK))
    assert abs(ext - 0.05) < 1e-9  # the disc's diameter
    assert np.abs(a["action"][..., :3]).max() <= 0.3 * ext + 1e-6
    assert np.linalg.norm(a["action"][..., 3:], axis=-1).max() <= np.deg2rad(15.0) + 1e-5
    # three records per motion: the remaining displacement is 3/3, 2/3, 1/3 of the motion
    # and the final cloud is shared
    sub = a["extra_substep"]
    first = np.nonzero(sub == 0)[0]
    pairs = [(i, j, k) for i in first for j in np.nonzero(
        (a["context_id"] == a["context_id"][i]) & (sub > 0))[0] for k in [int(sub[j])]]
    assert len(pairs) >= 2 * (NUM // 3) - 4
    for i, j, k in pairs[:20]:
        np.testing.assert_allclose(a["action"][j], (3 - k) / 3 * a["action"][i], atol=1e-6)
        np.testing.assert_array_equal(a["goal"][j], a["goal"][i])
    # the goal differs from the current cloud by about the applied motion
    moved = np.abs(a["goal"].mean(1) - a["current"].mean(1)).max(-1)
    assert np.median(moved) > 1e-3
    # the grasp point sits in the cloud's neighbourhood
    d = np.linalg.norm(a["current"] - a["grasp_points"], axis=-1).min(-1)
    assert np.median(d) < 0.01


def test_dataset_is_reused(data_dir, arrays):
    before = (data_dir / "manifest.json").read_text()
    logs = []
    C.build_controller_dataset(TASK, data_dir, num_samples=NUM, seed=0, cfg=CFG,
                               progress=False, log=logs.append)
    assert (data_dir / "manifest.json").read_text() == before
    assert any("reusing" in s for s in logs)
    assert json.loads(before)["counts"]["records"] == NUM


def test_bad_inputs():
    with pytest.raises(ValueError, match="unknown task"):
        C.generate_controller_data("folding", 4)
    with pytest.raises(ValueError, match="num"):
        C.generate_controller_data(TASK, 0)
    with pytest.raises(ValueError, match="backend"):
        C.generate_controller_data(TASK, 4, backend="gpu")
    with pytest.raises(ValueError, match="substeps"):
        C.ControllerDataConfig(substeps=0).validate()
    with pytest.raises(ValueError, match="pre_translation_range"):
        C.ControllerDataConfig(pre_translation_range=((1, 0),) * 3).validate()
    with pytest.raises(ValueError, match="lacks field"):
        C.training_arrays({"current": np.zeros((2, 16, 3), np.float32)})


def test_sample_motions_rigid_pair():
    """Bimanual motions with no independent part keep the gripper distance (rigid pair)."""
    gp = np.array([[[-0.04, 0.0, 0.03], [0.04, 0.0, 0.03]]] * 8, np.float32)
    a = np.asarray(C.sample_motions(jax.random.key(0), gp, 0.08, (-0.3,) * 3, (0.3,) * 3,
                                    np.deg2rad(60), 0.0))
    assert a.shape == (8, 2, 6)
    np.testing.assert_allclose(a[:, 0, 3:], a[:, 1, 3:])
    from diffdef_jax.geometry import rotvec_to_matrix

    R = np.asarray(rotvec_to_matrix(a[:, 0, 3:]))
    new = gp + a[..., :3]
    np.testing.assert_allclose(new[:, 1] - new[:, 0],
                               np.einsum("bij,bj->bi", R, gp[:, 1] - gp[:, 0]), atol=1e-6)


@pytest.mark.parametrize("task", ["retraction", "packaging"])
def test_relabelled_action_reproduces_its_transform(task):
    """Two random motions (with rotations) from settled contexts; the relabelled action from the
    first state's gripper poses to the last one's, executed as ONE action from the first state,
    lands every gripper on the last state's pose."""
    scene = build_scene(task)
    sim = Simulator(scene, "c")
    try:
        B, G = 3, scene.num_grippers
        ctx = jax.vmap(tasks.get(task).sample_context)(jax.random.split(jax.random.key(5), B))
        start = sim.reset(ctx)
        gp = np.asarray(start.gripper_pos, np.float32)
        mot = np.stack([np.asarray(C.sample_motions(jax.random.key(k), gp, 0.05, (-0.2,) * 3,
                                                    (0.2,) * 3, np.deg2rad(40), 0.25))
                        for k in (1, 2)], 1)  # (B, 2, G, 6)
        end, _ = sim.rollout(start, mot)
        a = C.relabel_action(start.gripper_pos, start.gripper_quat, end.gripper_pos,
                             end.gripper_quat)
        assert a.shape == (B, G, 6)
        # two rotations compose: the relabelled one is not their sum
        assert np.abs(a[..., 3:] - mot[..., 3:].sum(1)).max() > 1e-3
        once = sim.step(start, a)
    finally:
        sim.close()
    np.testing.assert_allclose(once.gripper_pos, end.gripper_pos, atol=1e-5)
    dq = np.abs(np.einsum("bgi,bgi->bg", np.asarray(once.gripper_quat),
                          np.asarray(end.gripper_quat)))
    np.testing.assert_allclose(dq, 1.0, atol=1e-5)  # same orientation (q and -q alike)


def test_hindsight_walk_pairs():
    """A 2-motion walk with hindsight: every earlier state is paired with each motion's end;
    an action of a pair from the walk's rest start equals the sum of the walk's translations
    up to that end (a pair spanning several motions), and the records per walk match."""
    cfg = C.ControllerDataConfig(batch_size=4, max_rotation_deg=0.0, pre_max_rotation_deg=0.0,
                                 substeps=2, motions=2, hindsight=True, obs=OBS)
    assert cfg.records_per_walk == (1 + 2) + (1 + 2 + 2)
    a, meta = C.generate_controller_data(TASK, 4 * cfg.records_per_walk, seed=3, cfg=cfg,
                                         progress=False)
    assert meta["counts"]["unstable_walks_dropped"] == 0
    ids = a["context_id"]
    assert np.all(np.bincount(ids) == cfg.records_per_walk)
    for c in range(4):
        w = ids == c
        sub, mot, act = a["extra_substep"][w], a["extra_motion"][w], a["action"][w]
        # the rest start (sub -1, first record of each motion's group) to motion 0's end, and
        # to motion 1's end: the second spans the first plus motion 1's own translation
        r0 = act[(mot == 0) & (sub == -1)][0, 0, :3]
        m1_start = act[(mot == 1) & (sub == 0)][0, 0, :3]  # motion 1 alone
        r1 = act[(mot == 1) & (sub == -1)][0, 0, :3]
        np.testing.assert_allclose(r1, r0 + m1_start, atol=1e-6)
        # the goal of every pair with one motion index is that motion's end cloud
        for m in (0, 1):
            g = a["goal"][w][mot == m]
            np.testing.assert_array_equal(g, np.broadcast_to(g[:1], g.shape))


def test_training_checkpoint_and_heldout_error(trained, arrays):
    model, wd = trained
    a, _ = arrays
    tr = C.training_arrays({k: v[:NUM_TRAIN] for k, v in a.items()})
    te = C.training_arrays({k: v[NUM_TRAIN:] for k, v in a.items()})
    err = TC.controller_errors(model, te, tr)
    print("held-out", err)
    assert err["trans_err_mm"] < 0.75 * err["baseline_trans_err_mm"], err
    # the checkpoint restores the same controller
    again = TC.load_controller(wd)
    np.testing.assert_allclose(TC.predict_actions(again, te), TC.predict_actions(model, te),
                               atol=1e-5)
    logs = [json.loads(x) for x in (wd / "metrics.jsonl").read_text().splitlines()]
    assert logs[-1]["step"] == STEPS and logs[-1]["loss"] < logs[0]["loss"]


def test_servo_trained_controller_halves_chamfer(trained):
    """Goals produced by known actions (two moves of 14-18 mm, beyond one training motion)
    from settled random contexts; the TRAINED controller servos toward them on the C backend
    and must at least halve the Chamfer distance (the 64-point re-observation floor is
    ~3.5e-5, the initial distance ~2e-4)."""
    model, _ = trained
    scene = build_scene(TASK)
    sim = Simulator(scene, "c")
    try:
        B = 4
        ctx = jax.vmap(retraction.sample_context)(jax.random.split(jax.random.key(11), B))
        start = sim.reset(ctx)
        a = np.zeros((B, 2, 1, 6), np.float32)
        a[:, :, 0, :3] = np.array([[0.0, -0.016, 0.008], [0.012, -0.012, 0.004],
                                   [-0.012, -0.014, 0.006], [0.006, -0.016, 0.0]])[:, None]
        goal_state, _ = sim.rollout(start, a)
        goals, _ = observe_batch(scene, OBS, jax.random.split(jax.random.key(3), B),
                                   goal_state.particles, ctx)
        cfg = S.ServoConfig(obs=OBS, stop_chamfer=0.0)
        r = S.servo(scene, model, start, goals, jax.random.key(1), cfg, backend="c", sim=sim)
    finally:
        sim.close()
    T = tasks.get(TASK).max_plans
    assert r["chamfer"].shape == (B, T) and r["cloud"].shape == (B, T, 64, 3)
    assert r["action"].shape == (B, T, 1, 6) and r["particles"].shape[:2] == (B, T)
    assert not r["unstable"].any()
    assert np.all(np.linalg.norm(r["action"][..., 3:], axis=-1) <= np.deg2rad(30) + 1e-5)
    # a plan that did not run has a zero action; num_plans counts the ones that ran
    np.testing.assert_array_equal(r["num_plans"], r["active"].sum(1))
    assert np.all(r["action"][~r["active"]] == 0)
    s = S.summarize(r)
    print("servo", s, r["chamfer"], r["final_chamfer"])
    assert s["final_chamfer"] <= 0.5 * s["initial_chamfer"], s


def test_cli_registered_and_rejects_bad_num(capsys):
    from diffdef_jax import cli

    assert cli.main(["gen-controller-data", "--task", TASK, "--num", "0", "--out", "/nonexistent"
                     ]) == 2
    assert "--num must be >= 1" in capsys.readouterr().err


@pytest.mark.slow
def test_cli_writes_dataset(tmp_path):
    import gin

    from diffdef_jax import cli

    out = tmp_path / "cli"
    try:
        rc = cli.main(["gen-controller-data", "--task", "packaging", "--num", "6", "--out",
                       str(out), "--batch-size", "2", "--no-progress", "--gin_binding",
                       "diffdef_jax.sim.observe.ObsConfig.num_points = 64",
                       "--gin_binding", "diffdef_jax.sim.observe.ObsConfig.subdiv = 2"])
    finally:
        gin.clear_config()
    assert rc == 0
    a, man = store.read_dataset(out)
    assert man.kind == "controller" and man.task == "packaging" and man.num_records == 6
    assert a["action"].shape == (6, 2, 6) and a["current"].shape == (6, 64, 3)


def test_packaging_pre_range_covers_the_expert_lift():
    """The controller data's random first action reaches the packaging expert's carry height
    (the range is in pillow extents: the 6x4x2 pillow's long side, 10 cm)."""
    from diffdef_jax.sim import tasks
    from diffdef_jax.sim.experts import PackagingExpert

    task = tasks.get("packaging")
    ext = C.object_extent(build_scene(task))
    assert abs(ext - 0.10) < 1e-9
    lo, hi = np.asarray(task.controller_pre_range)[2]
    assert lo <= 0.0 and hi * ext >= PackagingExpert().lift - 1e-9


def test_first_action_is_turned_with_the_tissue_pose():
    """The task's per-axis first-action range is in the tissue frame: a posed context turns it
    by its yaw (exactly the drawn action at yaw 0); the extent ignores the pose."""
    from diffdef_jax.sim.tasks import retraction as R

    ranges = R.RetractionRanges(tissue_xy=((-0.02, 0.02), (-0.02, 0.02)), tissue_yaw=(-0.6, 0.6))
    sc, sc0 = build_scene("retraction", R.TissueConfig(ranges=ranges)), build_scene("retraction")
    keys = jax.random.split(jax.random.key(2), 5)
    c = jax.vmap(lambda k: R.sample_context(k, sc.cfg))(keys)
    c0 = jax.vmap(lambda k: R.sample_context(k, sc0.cfg))(keys)
    a = np.random.default_rng(0).normal(size=(5, 1, 6)).astype(np.float32)
    np.testing.assert_array_equal(C.posed_actions(sc0, c0, a), a)
    b = C.posed_actions(sc, c, a)
    np.testing.assert_array_equal(b[..., 2], a[..., 2])
    turn = np.arctan2(b[:, 0, 1], b[:, 0, 0]) - np.arctan2(a[:, 0, 1], a[:, 0, 0])
    yaw = np.asarray(c.tissue_pose)[:, 2]
    assert np.abs(yaw).min() > 0.01
    np.testing.assert_allclose(np.angle(np.exp(1j * (turn - yaw))), 0, atol=1e-5)
    np.testing.assert_array_equal(C.object_extent(sc, c), C.object_extent(sc0, c0))


def test_goal_after_release_pairs_the_released_shape():
    """Packaging lets go at the end of a servo: with ``goal_after_release`` the same seed draws
    the same walks (currents and relabelled actions unchanged) and only the goals change, to
    the pillow observed after the grippers let go and it settled, which lies lower (it drops
    onto the table / box floor). A task that never lets go refuses the setting."""
    base = dict(batch_size=4, pre_max_rotation_deg=0.0, substeps=1, obs=OBS)
    held, _ = C.generate_controller_data("packaging", 8, seed=5, progress=False,
                                         cfg=C.ControllerDataConfig(**base))
    let_go, _ = C.generate_controller_data("packaging", 8, seed=5, progress=False,
                                           cfg=C.ControllerDataConfig(**base,
                                                                      goal_after_release=True))
    np.testing.assert_array_equal(let_go["current"], held["current"])
    np.testing.assert_array_equal(let_go["action"], held["action"])
    moved = np.linalg.norm(let_go["goal"].mean(1) - held["goal"].mean(1), axis=-1)
    assert np.median(moved) > 1e-3, moved  # the release moves the pillow by millimetres
    assert let_go["goal"][..., 2].mean() < held["goal"][..., 2].mean()
    with pytest.raises(ValueError, match="goal_after_release"):
        C.generate_controller_data(TASK, 4, cfg=C.ControllerDataConfig(goal_after_release=True),
                                   progress=False)


def test_training_arrays_frames(arrays):
    """The fixed frame (frame_size 0) is the clouds centred on the current mean times
    CLOUD_SCALE with the translations in metres, as the servo reads them. The size frame gives
    one input per shape whatever its size: the records scaled by 2 about the origin (clouds,
    grasp points and translations) yield the same frame clouds and frame translations, and its
    current clouds have RMS radius frame_size."""
    a = {k: arrays[0][k][:16] for k in ("current", "goal", "action", "grasp_points")}
    fixed = C.training_arrays(a)
    mu = a["current"].mean(1, keepdims=True)
    np.testing.assert_allclose(fixed["current"][..., :3], (a["current"] - mu) * C.CLOUD_SCALE,
                               rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(fixed["translation"], a["action"][..., :3])
    size = C.training_arrays(a, frame_size=1.5)
    r = np.sqrt(((size["current"][..., :3]) ** 2).sum(-1).mean(-1))
    np.testing.assert_allclose(r, 1.5, rtol=1e-4)
    big = dict(a, current=2 * a["current"], goal=2 * a["goal"], grasp_points=2 * a["grasp_points"],
               action=np.concatenate([2 * a["action"][..., :3], a["action"][..., 3:]], -1))
    size2 = C.training_arrays(big, frame_size=1.5)
    for k in ("current", "goal", "translation", "rotvec", "mask"):
        np.testing.assert_allclose(size2[k], size[k], rtol=1e-4, atol=1e-6)
    assert not np.allclose(size["translation"], fixed["translation"], rtol=1e-2)
