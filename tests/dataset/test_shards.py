"""The episode store: exact round trip, every chunk written (so truncation is detectable), atomic publish."""

import numpy as np
import pytest

from clothsim.episodes import Episodes
from dataset.shards import open_episode_group, read_episodes, write_episode_group


def episodes(num: int, fill=None) -> Episodes:
    rng = np.random.default_rng(num)
    pos = rng.normal(size=(num, 9, 4, 3)).astype(np.float32) if fill is None else np.full((num, 9, 4, 3), fill,
                                                                                          np.float32)
    return Episodes(pos, pos[:, 1:, 0] - pos[:, :-1, 0], np.zeros((num, 4), bool), np.zeros(num, np.int64),
                    np.arange(num, dtype=np.int64) * (fill is None))


def test_round_trip_is_exact(tmp_path):
    eps = episodes(5)
    write_episode_group(tmp_path / "s.zarr", eps, {"kind": "test", "seed": 4})
    g = open_episode_group(tmp_path / "s.zarr", kind="test")
    back = read_episodes(g)
    for name, arr in eps.arrays().items():
        np.testing.assert_array_equal(getattr(back, name), arr)
        assert getattr(back, name).dtype == arr.dtype
    assert g.attrs["seed"] == 4 and g.attrs["complete"]
    with pytest.raises(ValueError, match="is a 'test' store, expected 'split'"):
        open_episode_group(tmp_path / "s.zarr", kind="split")


def test_all_zero_data_still_writes_every_chunk(tmp_path):
    write_episode_group(tmp_path / "z.zarr", episodes(3, fill=0.0), {"kind": "test"})
    g = open_episode_group(tmp_path / "z.zarr")  # would report "truncated" if zero chunks were skipped
    assert all(g[name].nchunks_initialized == g[name].nchunks for name in g.array_keys())


def test_publish_never_replaces_and_leaves_no_temp(tmp_path):
    write_episode_group(tmp_path / "s.zarr", episodes(2), {"kind": "test"})
    with pytest.raises(ValueError, match="already exists"):
        write_episode_group(tmp_path / "s.zarr", episodes(3), {"kind": "test"})
    assert open_episode_group(tmp_path / "s.zarr")["positions"].shape[0] == 2
    assert [p.name for p in tmp_path.iterdir()] == ["s.zarr"]
