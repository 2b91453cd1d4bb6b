"""Sample-and-filter: the tasks' geometric goal checks (hand cases) and the pick rule."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from diffdef_jax import validate
from diffdef_jax.eval import goal_filter
from diffdef_jax.experiment import settings as settings_lib
from diffdef_jax.sim import tasks
from diffdef_jax.sim.tasks import packaging, retraction


def test_tool_clearance_counts_points_within_the_margin():
    tool = np.zeros((1, 3), np.float32)  # one tool point at the origin
    goal = np.array([[0.001, 0, 0], [0.0, 0.005, 0], [0, 0, -0.0029], [0.01, 0.01, 0]],
                    np.float32)
    assert float(retraction.goal_tool_clearance(goal, tool, 0.003)) == pytest.approx(0.5)
    assert float(retraction.goal_tool_clearance(goal, tool, 0.0)) == 1.0
    # batched: (B, S) goals against (B, 1) contexts
    b = retraction.goal_tool_clearance(np.stack([goal, goal + 1.0])[:, None],
                                       np.stack([tool, tool])[:, None], 0.003)
    np.testing.assert_allclose(np.asarray(b), [[0.5], [1.0]])


def _box_cloud(yaw, centre=(0.2, -0.1), half=(0.07, 0.05), top=0.05, n=40):
    """Points on the rim and floor outline of a yawed rectangle (a box seen from above)."""
    t = np.linspace(-1, 1, n)
    u = np.concatenate([t * half[0], t * half[0], np.full(n, -half[0]), np.full(n, half[0])])
    v = np.concatenate([np.full(n, -half[1]), np.full(n, half[1]), t * half[1], t * half[1]])
    c, s = np.cos(yaw), np.sin(yaw)
    x, y = c * u - s * v + centre[0], s * u + c * v + centre[1]
    z = np.where(np.arange(4 * n) % 2 == 0, top, 0.0)
    return np.stack([x, y, z], -1).astype(np.float32)


def test_box_footprint_recovers_a_yawed_rectangle():
    cloud = _box_cloud(0.3)
    (c, s), lo, hi, top = packaging.box_footprint(cloud)
    yaw = float(np.arctan2(s, c))
    assert yaw == pytest.approx(0.3, abs=np.pi / 180)  # the 1-degree grid
    ext = np.sort(np.asarray(hi - lo))
    np.testing.assert_allclose(ext, [0.10, 0.14], atol=2e-3)
    assert float(top) == pytest.approx(0.05)


def test_inside_box_share_hand_case():
    cloud = _box_cloud(0.3)
    c, s = np.cos(0.3), np.sin(0.3)
    local = np.array([[0.0, 0.0], [0.05, 0.03], [0.065, 0.0], [0.2, 0.0]])  # box-frame xy
    xy = np.stack([c * local[:, 0] - s * local[:, 1] + 0.2,
                   s * local[:, 0] + c * local[:, 1] - 0.1], -1)
    goal = np.concatenate([xy, np.full((4, 1), 0.02)], -1).astype(np.float32)
    # margin 0: the first three are inside the 7 x 5 cm half extents; 1 cm: the third is not
    assert float(packaging.goal_inside_box_share(goal, cloud, 0.0)) == pytest.approx(0.75)
    assert float(packaging.goal_inside_box_share(goal, cloud, 0.01)) == pytest.approx(0.5)
    high = goal.copy()
    high[:, 2] = 0.06  # above the cloud's top: nothing is inside
    assert float(packaging.goal_inside_box_share(high, cloud, 0.0)) == 0.0


def test_pick_is_the_first_passing_draw_else_the_best():
    scores = np.array([[0.9, 1.0, 1.0], [0.5, 0.8, 0.8], [1.0, 0.2, 1.0]])
    idx, passed = goal_filter.pick(scores, 1.0)
    np.testing.assert_array_equal(idx, [1, 1, 0])
    np.testing.assert_array_equal(passed, [True, False, True])
    with pytest.raises(ValueError, match=r"\(C, S\)"):
        goal_filter.pick(np.zeros(3), 1.0)


def test_filter_goals_reorders_and_counts_draws():
    task = tasks.get("retraction")
    tool = np.zeros((2, 1, 3), np.float32)
    far, near = np.full((4, 3), 0.05, np.float32), np.full((4, 3), 0.001, np.float32)
    samples = np.stack([np.stack([near, near, far, far + 0.01]),  # context 0: draw 2 passes
                        np.stack([near, near, near, near])])  # context 1: none passes
    out = goal_filter.filter_goals(task, samples, tool, margin=0.003)
    np.testing.assert_array_equal(out["pick"], [2, 0])
    np.testing.assert_array_equal(out["draws"], [3, 4])
    np.testing.assert_array_equal(out["passed"], [True, False])
    np.testing.assert_allclose(out["samples"][0], samples[0][[2, 0, 1, 3]])
    np.testing.assert_allclose(out["samples"][1], samples[1])
    assert out["margin"] == 0.003
    assert goal_filter.filter_goals(task, samples, tool)["margin"] == task.goal_check_margin


def test_every_task_has_a_goal_check():
    for name in tasks.names():
        t = tasks.get(name)
        assert t.goal_check is not None and t.goal_check_margin >= 0


@pytest.mark.parametrize("field, value", [("goal_filter_threshold", 1.5),
                                          ("goal_filter_margin", -0.01),
                                          ("goal_filter", 1)])
def test_goal_filter_settings_are_checked(field, value):
    ev = dataclasses.replace(settings_lib.EvalSettings(), **{field: value})
    with pytest.raises(ValueError, match=f"evaluation.{field}"):
        validate.check_settings({"evaluation": ev}, "retraction")
