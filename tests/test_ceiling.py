"""The controller's ceiling: each context's demonstrated mode from its own key, the closed-loop
fields (``eval.goals.closed_loop_trials``, shared with the evaluation), and the ceiling's rows
in the report and the sweep recomputed from their trials."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from diffdef_jax import atomic
from diffdef_jax.eval import ceiling, goals, report


def test_demonstrated_mode_is_drawn_from_the_contexts_key():
    ids = np.arange(100, 164)
    modes = ceiling.demonstrated_modes(3, ids, 2)
    base = jax.random.fold_in(jax.random.key(3), ceiling.SALT)
    want = [int(jax.random.randint(jax.random.fold_in(jax.random.fold_in(base, 0), int(c)), (),
                                   0, 2)) for c in ids]
    np.testing.assert_array_equal(modes, want)  # the explicit key: seed, salt, context id
    np.testing.assert_array_equal(modes, ceiling.demonstrated_modes(3, ids, 2))  # same seed
    # a context's mode does not depend on the other contexts evaluated with it
    np.testing.assert_array_equal(ceiling.demonstrated_modes(3, ids[::-1], 2), modes[::-1])
    np.testing.assert_array_equal(ceiling.demonstrated_modes(3, ids[5:9], 2), modes[5:9])
    assert set(modes.tolist()) == {0, 1}
    assert not np.array_equal(ceiling.demonstrated_modes(4, ids, 2), modes)  # another seed
    three = ceiling.demonstrated_modes(3, ids, 3)
    assert three.min() >= 0 and three.max() <= 2 and three.dtype == np.int32
    with pytest.raises(ValueError, match="num_modes"):
        ceiling.demonstrated_modes(3, ids, 0)


def test_goal_clouds_pick_each_contexts_mode():
    rng = np.random.default_rng(0)
    test = {"goals": rng.normal(size=(6, 2, 8, 3)).astype(np.float32),
            "context_id": np.arange(10, 16)}
    goals, mode = ceiling.goal_clouds("retraction", "demonstrated", test, seed=1)
    np.testing.assert_array_equal(mode, ceiling.demonstrated_modes(1, test["context_id"], 2))
    np.testing.assert_array_equal(goals, test["goals"][np.arange(6), mode])
    goals, mode = ceiling.goal_clouds("retraction", "mode1", test)
    np.testing.assert_array_equal(goals, test["goals"][:, 1])
    assert (mode == 1).all()
    with pytest.raises(ValueError, match="2 modes"):
        ceiling.goal_clouds("retraction", "mode2", test)
    with pytest.raises(ValueError, match="unknown goal kind"):
        ceiling.goal_clouds("retraction", "median", test)


def test_closed_loop_trials_fields():
    rng = np.random.default_rng(1)
    c, n = 4, 16
    gt = rng.normal(size=(c, 2, n, 3)).astype(np.float32)
    final = gt[:, 0] + 0.01 * rng.normal(size=(c, n, 3)).astype(np.float32)
    sv = {"unstable": np.array([False, True, False, False]),
          "tool_contact": np.array([True, False, False, True]),
          "task_fraction": np.array([0.5, 0.9, 1.0, 0.99]),
          "final_chamfer": np.array([1e-4, 2e-4, 3e-4, 4e-4], np.float32),
          "num_plans": np.array([1, 2, 3, 4]), "final_cloud": final}
    r = goals.closed_loop_trials("retraction", sv, gt)  # the ceiling's and the evaluation's
    near, _ = goals.nearest_chamfer(final, gt)
    np.testing.assert_allclose(r["final_chamfer"][[0, 2, 3]], near[[0, 2, 3]])
    np.testing.assert_allclose(r["final_goal_chamfer"][[0, 2, 3]], [1e-4, 3e-4, 4e-4],
                               rtol=1e-6)
    assert np.isnan(r["final_chamfer"][1]) and np.isnan(r["final_goal_chamfer"][1])
    assert np.isnan(r["task_fraction"][1])
    np.testing.assert_array_equal(r["tool_contact"], sv["tool_contact"])
    assert not goals.closed_loop_trials("packaging", sv, gt)["tool_contact"].any()  # no tool


def _row_results(rng, c, contact_p, frac, goal_cham):
    unstable = np.zeros(c, bool)
    unstable[0] = True
    return {"context_id": np.arange(c), "unstable": unstable,
            "tool_contact": rng.random(c) < contact_p,
            "task_fraction": np.where(unstable, np.nan, np.clip(rng.normal(frac, 0.03, c), 0, 1)),
            "goal_chamfer": np.full(c, goal_cham),
            "final_chamfer": np.where(unstable, np.nan, rng.lognormal(np.log(3e-5), 0.3, c)),
            "final_goal_chamfer": np.where(unstable, np.nan, rng.lognormal(np.log(2e-5), 0.4, c)),
            "num_plans": rng.integers(1, 7, c)}


def _recomputed(r: dict) -> dict:
    """The ceiling row's metrics recomputed by hand from its per-trial arrays."""
    ok = ~r["unstable"]
    free = ok & ~r["tool_contact"]
    return {"collision_avoidance_pct": 100 * free.sum() / ok.sum(),
            "success_pct": 100 * np.mean(r["task_fraction"][free] >= 0.99),
            "median_task_pct": 100 * np.median(r["task_fraction"][free]),
            "final_chamfer_median": np.median(r["final_chamfer"][ok]),
            "final_goal_chamfer_median": np.median(r["final_goal_chamfer"][ok]),
            "final_goal_chamfer_mean": np.mean(r["final_goal_chamfer"][ok]),
            "goal_chamfer_median": np.median(r["goal_chamfer"][ok]),
            "mean_plans": np.mean(r["num_plans"][ok])}


def test_ceiling_rows_in_the_report_and_the_sweep_equal_their_trials(tmp_path):
    rng = np.random.default_rng(2)
    cdir = tmp_path / "ceilings" / "retraction-test-abc"
    rows = {}
    for row, p, frac, gc in (("demonstrated", 0.05, 0.995, 0.0),
                             ("demonstrated_average", 0.7, 0.9, 4e-5)):
        rows[row] = _row_results(rng, 30, p, frac, gc)
        (cdir / row).mkdir(parents=True)
        np.savez(cdir / row / "results.npz", **rows[row])
        atomic.write_json(cdir / row / "meta.json", {"task": "retraction", "model": row})
    docs, dirs = {}, {}
    for name, model in (("r10", "diffdef"), ("dgn", "defgoalnet")):
        ev = tmp_path / name / "eval"
        ev.mkdir(parents=True)
        own = _row_results(rng, 30, 0.3, 0.97, 5e-5)
        np.savez(ev / "results.npz", **own)
        atomic.write_json(ev / "meta.json", {"task": "retraction", "model": model})
        dirs[name] = tmp_path / name / "report"
        out = report.write_report(ev, dirs[name], meta={"experiment": name, "num_demos": 1000,
                                                        "ceiling_key": "k1"},
                                  log=lambda m: None, mp4=False, ceiling_dir=cdir)
        assert out["metrics"]["final_goal_chamfer_median"] == pytest.approx(
            np.median(own["final_goal_chamfer"][~own["unstable"]]))
        docs[name] = json.loads((dirs[name] / "summary.json").read_text())
    doc = docs["r10"]
    assert set(doc["ceiling"]["rows"]) == set(ceiling.ROWS) and doc["ceiling"]["key"] == "k1"
    for row, r in rows.items():
        m = doc["ceiling"]["rows"][row]
        for k, v in _recomputed(r).items():
            assert m[k] == pytest.approx(v), (row, k)
        assert m["model"] == row and m["num_unstable"] == 1
        trials, _, meta = report.load_trials(dirs["r10"] / doc["ceiling"]["files"][row])
        np.testing.assert_array_equal(trials["tool_contact"], r["tool_contact"])
        assert meta["model"] == row
    md = (dirs["r10"] / "summary.md").read_text()
    assert "## The controller's ceiling" in md and "| demonstrated_average |" in md
    lines: list = []
    report.print_headline(dirs["r10"], log=lines.append)
    assert "ceiling, servoed to the demonstrated average goals" in lines[0]

    out = tmp_path / "sweep"
    sw = report.write_sweep("retraction", docs, out, report_dirs=dirs)
    table = {r["experiment"]: r for r in sw["rows"]}
    # both experiments share one ceiling (one key): one row each, after the models
    assert [r["experiment"] for r in sw["rows"]] == ["dgn", "r10", "demonstrated",
                                                     "demonstrated_average"]
    sj = json.loads((out / "sweep.json").read_text())
    assert [r["model"] for r in sj["rows"]][2:] == ["demonstrated", "demonstrated_average"]
    model_keys = set(sj["rows"][0]) - {"ceiling_key", "ceiling_of"}
    for r in sj["rows"][2:]:
        assert set(r) - {"ceiling_key", "ceiling_of"} == model_keys
        assert r["ceiling_of"] == ["r10", "dgn"] and r["num_demos"] is None
        assert all(c["p_vs_baseline"] is None for c in r["stats"].values())  # not tested
    for row, r in rows.items():
        want = _recomputed(r)
        got = table[row]
        assert got["final_goal_chamfer_median"] == pytest.approx(want["final_goal_chamfer_median"])
        assert got["collision_avoidance_pct"] == pytest.approx(want["collision_avoidance_pct"])
        assert got["stats"]["final_goal_chamfer"]["value"] == pytest.approx(
            report.MM2 * want["final_goal_chamfer_median"])
        assert got["stats"]["success"]["value"] == pytest.approx(want["success_pct"])
        assert got["stats"]["task_share"]["value"] == pytest.approx(want["median_task_pct"])
    assert "final_goal_chamfer_median" in sj["rows"][0]
    md = (out / "sweep.md").read_text()
    assert "| demonstrated | demonstrated goal | n/a | 30 |" in md
    assert "| demonstrated_average | demonstrated average | n/a | 30 |" in md
    assert (out / "sweep.png").stat().st_size > 1000
    # two ceilings (other controllers): one row pair each, named after their first experiment
    docs["dgn"]["ceiling"]["key"] = "k2"
    sw = report.write_sweep("retraction", docs, tmp_path / "sweep2", report_dirs=dirs)
    assert [r["experiment"] for r in sw["rows"]][2:] == [
        "demonstrated (dgn)", "demonstrated (r10)", "demonstrated_average (dgn)",
        "demonstrated_average (r10)"]
