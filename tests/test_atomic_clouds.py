import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from diffdef_jax import atomic
from diffdef_jax.clouds import check_cloud, load_cloud, read_ply, write_ply


def test_atomic_write_leaves_old_file_on_error(tmp_path):
    p = tmp_path / "a.json"
    atomic.write_json(p, {"v": 1})
    with pytest.raises(RuntimeError):
        with atomic.atomic_open(p, "wb") as f:
            f.write(b'{"v": 2')
            raise RuntimeError("crash mid-write")
    assert json.loads(p.read_text()) == {"v": 1}
    assert [x.name for x in tmp_path.iterdir()] == ["a.json"]  # no temp file left


def test_killed_writer_leaves_previous_version(tmp_path):
    p = tmp_path / "big.npy"
    atomic.write_npy(p, np.zeros(10))
    code = textwrap.dedent(f"""
        import os, signal
        from diffdef_jax import atomic
        with atomic.atomic_open({str(p)!r}, "wb") as f:
            f.write(b"x" * 1000)
            f.flush()
            os.kill(os.getpid(), signal.SIGKILL)
    """)
    r = subprocess.run([sys.executable, "-c", code], env={**os.environ})
    assert r.returncode != 0
    np.testing.assert_array_equal(np.load(p), np.zeros(10))


def test_written_files_get_the_umask_mode_not_0600(tmp_path):
    old = os.umask(0o022)
    try:
        atomic.write_text(tmp_path / "r.md", "x")
    finally:
        os.umask(old)
    assert (tmp_path / "r.md").stat().st_mode & 0o777 == 0o644


def test_write_npy_checksum_matches_file(tmp_path):
    p = tmp_path / "x.npy"
    digest = atomic.write_npy(p, np.arange(5, dtype=np.float32))
    assert digest == atomic.sha256_file(p)


@pytest.mark.parametrize(
    "bad, msg",
    [
        (np.zeros((10,)), "expected shape"),
        (np.zeros((20, 2)), "size 3"),
        (np.zeros((0, 3)), "empty"),
        (np.zeros((5, 3)), "at least 16"),
        (np.full((20, 3), np.nan), "NaN"),
        (np.array([["a", "b", "c"]] * 20), "dtype"),
    ],
)
def test_check_cloud_rejects(bad, msg):
    with pytest.raises(ValueError, match=msg):
        check_cloud(bad, "goal")


def test_ply_round_trip(tmp_path):
    pts = np.random.default_rng(0).normal(size=(50, 3)).astype(np.float32)
    write_ply(tmp_path / "c.ply", pts)
    np.testing.assert_allclose(read_ply(tmp_path / "c.ply"), pts, atol=1e-5)
    np.testing.assert_allclose(load_cloud(tmp_path / "c.ply"), pts, atol=1e-5)
    with pytest.raises(ValueError, match="not found"):
        load_cloud(tmp_path / "missing.npy")


def test_ply_binary_colours_and_errors(tmp_path):
    from plyfile import PlyData

    pts = np.random.default_rng(1).normal(size=(20, 3)).astype(np.float32)
    write_ply(tmp_path / "c.ply", pts, colors=np.full((20, 3), 300))
    ply = PlyData.read(str(tmp_path / "c.ply"))
    assert ply.text and ply["vertex"]["red"].tolist() == [255] * 20  # clipped to uchar
    ply.text, ply.byte_order = False, "<"
    ply.write(str(tmp_path / "b.ply"))
    np.testing.assert_array_equal(read_ply(tmp_path / "b.ply"), pts)
    (tmp_path / "cut.ply").write_bytes((tmp_path / "b.ply").read_bytes()[:-20])
    (tmp_path / "txt.ply").write_text("hello")
    (tmp_path / "hdr.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\n")
    (tmp_path / "ab.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 1\nproperty float a\nend_header\n1\n")
    for name, msg in [("cut", "truncated"), ("txt", "not a PLY"), ("hdr", "not a PLY"),
                      ("ab", "x/y/z")]:
        with pytest.raises(ValueError, match=msg):
            read_ply(tmp_path / f"{name}.ply")
    with pytest.raises(ValueError, match="colors"):
        write_ply(tmp_path / "d.ply", pts, colors=np.zeros((3, 3)))
    assert not (tmp_path / "d.ply").exists()
