"""The one MP4 writer: odd sizes padded, float frames clipped, atomic, bad input rejected."""

import numpy as np
import pytest

from diffdef_jax.video import read_frames, write_mp4


def test_write_mp4_round_trip_pads_odd_sizes(tmp_path):
    rng = np.random.default_rng(0)
    frames = np.zeros((4, 31, 45, 3), np.uint8)
    frames[:, :, :20] = 200  # a block the codec keeps
    frames[2] = rng.integers(0, 255, size=(31, 45, 3))
    p = write_mp4(tmp_path / "v.mp4", frames, fps=5)
    back = read_frames(p)
    assert back.shape == (4, 32, 46, 3)
    assert np.abs(back[0, :31, :45].astype(int) - frames[0]).mean() < 8
    assert [f.name for f in tmp_path.iterdir()] == ["v.mp4"]  # no temporary left behind
    write_mp4(p, frames[:2].astype(np.float32) + 400.0, fps=5)  # clipped to 255, replaced
    assert read_frames(p).shape[0] == 2 and read_frames(p).mean() > 240


@pytest.mark.parametrize("bad", [np.zeros((0, 8, 8, 3)), np.zeros((2, 8, 8)),
                                 np.full((1, 8, 8, 3), np.nan)])
def test_write_mp4_rejects_bad_frames(tmp_path, bad):
    with pytest.raises(ValueError, match="frames"):
        write_mp4(tmp_path / "v.mp4", bad)
    assert not (tmp_path / "v.mp4").exists()
