"""The on-disk dataset store, splits and `diffdef export` (no simulator needed)."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from diffdef_jax.cli import main as cli_main
from diffdef_jax.clouds import read_ply
from diffdef_jax.data import splits, store


def _demos(n=6, N=32, M=20, P=40, seed=0, K=2):
    rng = np.random.default_rng(seed)
    f = lambda *s: rng.normal(size=s).astype(np.float32)
    arrays = {
        "current": f(n, N, 3), "context": f(n, M, 3), "goal": f(n, N, 3),
        "start_particles": f(n, P, 3), "goal_particles": f(n, P, 3),
        "context_params": f(n, 4), "mode": (np.arange(n) % K).astype(np.int32),
        "mode_value": f(n), "context_id": (np.arange(n) // K).astype(np.int32),
        "metric_past_plane": rng.uniform(size=n).astype(np.float32),
    }
    meta = {"kind": "demos", "task": "retraction", "seed": seed,
            "config": {"num": n, "gin": "a = 1\n", "sizes": (1, 2)},
            "meta": {"context_param_names": ["x", "y", "z", "angle"]}}
    return arrays, meta


def test_round_trip(tmp_path):
    arrays, meta = _demos()
    m = store.write_dataset(tmp_path / "d", arrays, meta)
    back, m2 = store.read_dataset(tmp_path / "d")
    assert set(back) == set(arrays)
    for k in arrays:
        np.testing.assert_array_equal(back[k], arrays[k])
        assert back[k].dtype == arrays[k].dtype
    assert m2 == m
    assert m2.num_records == 6 and m2.dims == {"N": 32, "M": 20, "P": 40, "C": 4}
    assert m2.config["sizes"] == [1, 2] and m2.meta["context_param_names"][3] == "angle"
    man = json.loads((tmp_path / "d" / "manifest.json").read_text())
    assert man["schema_version"] == store.SCHEMA_VERSION
    assert man["files"]["goal"]["shape"] == [6, 32, 3]
    assert man["files"]["goal"]["sha256"] == store.atomic.sha256_file(
        tmp_path / "d" / man["files"]["goal"]["file"])
    # a partial read of one field
    only, _ = store.read_dataset(tmp_path / "d", fields=["goal"])
    assert list(only) == ["goal"]


def test_same_inputs_byte_identical(tmp_path):
    arrays, meta = _demos()
    store.write_dataset(tmp_path / "a", arrays, meta)
    store.write_dataset(tmp_path / "b", dict(arrays), dict(meta))
    names = sorted(p.name for p in (tmp_path / "a").iterdir())
    assert names == sorted(p.name for p in (tmp_path / "b").iterdir())
    for n in names:
        assert (tmp_path / "a" / n).read_bytes() == (tmp_path / "b" / n).read_bytes(), n


def _file_of(d, field):
    return d / json.loads((d / "manifest.json").read_text())["files"][field]["file"]


def test_corrupted_byte_detected(tmp_path):
    d = tmp_path / "d"
    store.write_dataset(d, *_demos())
    p = _file_of(d, "goal")
    raw = bytearray(p.read_bytes())
    raw[-5] ^= 0xFF
    p.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match=r"'goal' is corrupted \(checksum"):
        store.read_dataset(d)
    assert not store.is_complete(d)


def test_truncated_and_missing_file_detected(tmp_path):
    d = tmp_path / "d"
    store.write_dataset(d, *_demos())
    p = _file_of(d, "current")
    p.write_bytes(p.read_bytes()[:100])
    with pytest.raises(ValueError, match="'current' is truncated"):
        store.read_dataset(d, verify=False)
    p.unlink()
    with pytest.raises(ValueError, match="'current' is missing"):
        store.read_dataset(d)


def test_missing_dir_and_manifest(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        store.read_dataset(tmp_path / "nope")
    d = tmp_path / "d"
    store.write_dataset(d, *_demos())
    (d / "manifest.json").unlink()
    with pytest.raises(ValueError, match="no manifest.json"):
        store.read_dataset(d)


def test_schema_version_and_malformed_manifest(tmp_path):
    d = tmp_path / "d"
    store.write_dataset(d, *_demos())
    man = json.loads((d / "manifest.json").read_text())
    (d / "manifest.json").write_text(json.dumps({**man, "schema_version": 999}))
    with pytest.raises(ValueError, match="schema version 999 is not supported"):
        store.read_dataset(d)
    (d / "manifest.json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        store.read_dataset(d)
    bad = dict(man)
    del bad["files"]
    (d / "manifest.json").write_text(json.dumps(bad))
    with pytest.raises(ValueError, match="malformed manifest"):
        store.read_dataset(d)


def test_manifest_shape_mismatch_detected(tmp_path):
    d = tmp_path / "d"
    store.write_dataset(d, *_demos())
    man = json.loads((d / "manifest.json").read_text())
    man["files"]["goal"]["shape"] = [6, 31, 3]
    (d / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(ValueError, match="manifest says float32"):
        store.read_dataset(d)


@pytest.mark.parametrize(
    "mutate, msg",
    [
        (lambda a: a.update(goal=a["goal"][:, :5]), "dimension N is 5"),
        (lambda a: a.update(goal=a["goal"].astype(np.float64)), "must be float32"),
        (lambda a: a.pop("context"), r"requires field\(s\) \['context'\]"),
        (lambda a: a.update(bogus=a["mode"]), "unknown field 'bogus'"),
        (lambda a: a["current"].__setitem__((0, 0, 0), np.nan), "'current' contains 1 NaN/Inf"),
        (lambda a: a.update(mode=a["mode"][:3]), "has 3 records"),
        (lambda a: a.update(goal=a["goal"][..., :2]), r"must have shape \(records, N, 3\)"),
        (lambda a: a.update(context_params=a["context_params"][:, :3]), "4 entries but dim"),
    ],
)
def test_write_rejects_bad_arrays(tmp_path, mutate, msg):
    arrays, meta = _demos()
    mutate(arrays)
    with pytest.raises(ValueError, match=msg):
        store.write_dataset(tmp_path / "d", arrays, meta)
    assert not (tmp_path / "d" / "manifest.json").exists()


def test_write_rejects_bad_meta(tmp_path):
    arrays, meta = _demos()
    with pytest.raises(ValueError, match="unknown dataset kind 'nope'"):
        store.write_dataset(tmp_path / "d", arrays, {**meta, "kind": "nope"})
    with pytest.raises(ValueError, match="meta lacks 'seed'"):
        store.write_dataset(tmp_path / "d", arrays, {k: v for k, v in meta.items() if k != "seed"})


def test_rewrite_removes_stale_files(tmp_path):
    d = tmp_path / "d"
    store.write_dataset(d, *_demos(seed=0))
    store.write_dataset(d, *_demos(seed=1))
    npy = sorted(p.name for p in d.iterdir() if p.suffix == ".npy")
    assert len(npy) == 10  # one per field, old versions collected
    back, m = store.read_dataset(d)
    np.testing.assert_array_equal(back["goal"], _demos(seed=1)[0]["goal"])


def test_kill_mid_write_keeps_previous_dataset(tmp_path):
    """SIGKILL a writer while it writes a big new version; the old version must still read."""
    d = tmp_path / "d"
    old, meta = _demos(seed=0)
    store.write_dataset(d, old, meta)
    flag = tmp_path / "started"
    code = textwrap.dedent(f"""
        import pathlib, numpy as np
        from diffdef_jax import atomic
        from diffdef_jax.data import store
        real = atomic.write_bytes
        def slow(path, data):  # announce, then dawdle inside the first array write
            pathlib.Path({str(flag)!r}).write_text("x")
            with atomic.atomic_open(path, "wb") as f:
                for i in range(0, len(data), 4096):
                    f.write(data[i:i + 4096]); f.flush()
                    import time; time.sleep(0.05)
        atomic.write_bytes = slow
        rng = np.random.default_rng(1); n = 6
        a = {{k: v for k, v in np.load({str(tmp_path / "new.npz")!r}).items()}}
        store.write_dataset({str(d)!r}, a, {{"kind": "demos", "task": "retraction", "seed": 1,
            "config": {{}}, "meta": {{"context_param_names": ["x", "y", "z", "angle"]}}}})
    """)
    new, _ = _demos(n=200, seed=1)
    np.savez(tmp_path / "new.npz", **new)
    proc = subprocess.Popen([sys.executable, "-c", code], env={**os.environ})
    try:
        deadline = time.time() + 60
        while not flag.exists() and time.time() < deadline and proc.poll() is None:
            time.sleep(0.02)
        assert flag.exists(), "writer never started writing"
        time.sleep(0.2)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    assert [p for p in d.iterdir() if p.name.endswith(".tmp")], "not killed mid-write"
    back, m = store.read_dataset(d)
    assert m.seed == 0 and m.num_records == 6
    np.testing.assert_array_equal(back["goal"], old["goal"])
    # the next write cleans the debris up and succeeds
    store.write_dataset(d, old, meta)
    assert not [p for p in d.iterdir() if p.name.endswith(".tmp")]


def test_ensure_dataset_reuses_and_rebuilds(tmp_path):
    d = tmp_path / "d"
    calls = []

    def build(seed):
        def fn():
            calls.append(seed)
            a, m = _demos(seed=seed)
            m.pop("config")
            return a, m
        return fn

    cfg = {"task": "retraction", "num": 6}
    a1, m1 = store.ensure_dataset(d, cfg, build(0))
    a2, m2 = store.ensure_dataset(d, {"num": 6, "task": "retraction"}, build(0))
    assert calls == [0] and m2 == m1
    store.ensure_dataset(d, {**cfg, "num": 7}, build(1))  # other config -> rebuild
    assert calls == [0, 1]
    p = _file_of(d, "goal")
    p.write_bytes(p.read_bytes()[:-1])  # damage -> rebuild
    a4, m4 = store.ensure_dataset(d, {**cfg, "num": 7}, build(1))
    assert calls == [0, 1, 1] and m4.config["num"] == 7


def test_ensure_dataset_without_replace_refuses_other_configs(tmp_path):
    """``replace=False`` (what ``gen-demos`` passes without ``--overwrite``): a dataset of
    another config, or with an unreadable manifest, is refused before ``build_fn`` runs; the
    same config is reused; ``check_replace`` says which it would be."""
    d = tmp_path / "d"
    calls = []

    def build():
        calls.append(1)
        a, m = _demos()
        m.pop("config")
        return a, m

    cfg = {"task": "retraction", "num": 6}
    assert store.check_replace(d, cfg) == "build"
    store.ensure_dataset(d, cfg, build, replace=False)
    assert store.check_replace(d, cfg) == "reuse"
    store.ensure_dataset(d, cfg, build, replace=False)
    assert calls == [1]
    files = {p.name: p.read_bytes() for p in d.iterdir()}
    with pytest.raises(ValueError, match=r"dataset .*: holds a dataset of 6 records made with "
                       r"other arguments \(num: 6 -> 4\)"):
        store.ensure_dataset(d, {**cfg, "num": 4}, build, replace=False)
    assert calls == [1] and {p.name: p.read_bytes() for p in d.iterdir()} == files
    assert store.check_replace(d, {**cfg, "num": 4}, replace=True) == "replace"
    (d / "manifest.json").write_text("{not json")
    with pytest.raises(ValueError, match="manifest.json cannot be read"):
        store.check_replace(d, cfg)
    other = tmp_path / "other"
    other.mkdir()
    (other / "keep.npy").write_bytes(b"x")
    for replace in (False, True):
        with pytest.raises(ValueError, match="exists and is not a dataset directory"):
            store.check_replace(other, cfg, replace=replace)
    unfinished = tmp_path / "unfinished"  # arrays written, no manifest yet: resumed
    unfinished.mkdir()
    (unfinished / "goal.0123456789abcdef.npy").write_bytes(b"x")
    (unfinished / ".lock").write_bytes(b"")
    assert store.check_replace(unfinished, cfg) == "build"


def test_test_kind_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    R, K, N, M, P = 3, 4, 20, 18, 30
    f = lambda *s: rng.normal(size=s).astype(np.float32)
    arrays = {"current": f(R, N, 3), "context": f(R, M, 3), "goals": f(R, K, N, 3),
              "start_particles": f(R, P, 3), "goal_particles": f(R, K, P, 3),
              "context_params": f(R, 2), "modes": np.tile(np.arange(K, dtype=np.int32), (R, 1)),
              "mode_values": f(R, K), "context_id": np.arange(R, dtype=np.int32),
              "metric_inside": f(R, K)}
    meta = {"kind": "demos_test", "task": "packaging", "seed": 3, "config": {},
            "meta": {"context_param_names": ["x", "yaw"]}}
    store.write_dataset(tmp_path / "t", arrays, meta)
    back, m = store.read_dataset(tmp_path / "t")
    assert m.dims["K"] == K and back["goals"].shape == (R, K, N, 3)
    # export one mode's goal as PLY via the CLI
    out = tmp_path / "g.ply"
    assert cli_main(["export", str(tmp_path / "t"), "--index", "2", "--field", "goals",
                     "--mode", "1", "--out", str(out)]) == 0
    np.testing.assert_allclose(read_ply(out), arrays["goals"][2, 1], atol=1e-5)
    assert cli_main(["export", str(tmp_path / "t"), "--index", "2", "--field", "goals",
                     "--out", str(tmp_path / "g2.ply")]) == 2  # needs --mode


def test_export_ply_and_npy(tmp_path, capsys):
    d = tmp_path / "d"
    arrays, meta = _demos()
    store.write_dataset(d, arrays, meta)
    out = tmp_path / "goal.ply"
    assert cli_main(["export", str(d), "--index", "3", "--field", "goal", "--format", "ply",
                     "--out", str(out)]) == 0
    np.testing.assert_allclose(read_ply(out), arrays["goal"][3], atol=1e-5)
    assert cli_main(["export", str(d), "--index", "1", "--field", "context_params",
                     "--out", str(tmp_path / "p.npy")]) == 0
    np.testing.assert_array_equal(np.load(tmp_path / "p.npy"), arrays["context_params"][1])
    capsys.readouterr()
    assert cli_main(["export", str(d), "--index", "6", "--out", str(tmp_path / "x.ply")]) == 2
    assert "out of range" in capsys.readouterr().err
    assert cli_main(["export", str(d), "--index", "0", "--field", "nope",
                     "--out", str(tmp_path / "x.ply")]) == 2
    assert "no field 'nope'" in capsys.readouterr().err


def test_splits_nested_and_disjoint():
    ctx, strat = splits.demo_layout(7, 2)
    np.testing.assert_array_equal(ctx, [0, 0, 1, 1, 2, 2, 3])
    np.testing.assert_array_equal(strat, [0, 1, 0, 1, 0, 1, 0])
    assert splits.contexts_for_demos(1000, 2) == 500
    arrays = {"context_id": np.repeat(np.arange(500), 2).astype(np.int32),
              "x": np.arange(1000)}
    subs = splits.nested_subsets(arrays)
    assert [len(s["x"]) for s in subs.values()] == [10, 100, 1000]
    assert set(subs[10]["x"]) < set(subs[100]["x"]) < set(subs[1000]["x"])
    # every context in the 10/100 sets has both strategies
    for s in (10, 100):
        _, counts = np.unique(subs[s]["context_id"], return_counts=True)
        assert np.all(counts == 2)
    # train and test keys differ, and are deterministic
    import jax
    tr = jax.random.key_data(splits.context_keys(0, "train", range(50)))
    te = jax.random.key_data(splits.context_keys(0, "test", range(50)))
    again = jax.random.key_data(splits.context_keys(0, "train", range(50)))
    np.testing.assert_array_equal(tr, again)
    assert not ({tuple(k) for k in np.asarray(tr)} & {tuple(k) for k in np.asarray(te)})
    with pytest.raises(ValueError, match="unknown split"):
        splits.context_key(0, "val", 0)
    with pytest.raises(ValueError, match="not ordered"):
        splits.take_demos({"context_id": np.array([1, 0])}, 1)
    with pytest.raises(ValueError, match="cannot take 20"):
        splits.take_demos(arrays | {"x": np.arange(10), "context_id": np.arange(10)}, 20)
