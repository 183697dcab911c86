"""The one episode container: the simulator's batches (with their verdicts) and the dataset's rows."""

import numpy as np

from clothsim.episodes import EPISODE_ARRAYS, EpisodeBatch, Episodes, episode_shapes


def batch(num: int = 4, frames: int = 3, vertices: int = 5) -> EpisodeBatch:
    rng = np.random.default_rng(0)
    episodes = Episodes.allocate(num, frames, vertices)
    episodes.positions[:] = rng.normal(size=episodes.positions.shape)
    episodes.actions[:] = np.diff(episodes.positions[:, :, 0], axis=1)
    episodes.grasp_mask[:, 0] = True
    episodes.task[:] = np.arange(num) % 3
    episodes.episode_id[:] = 10 + np.arange(num)
    return EpisodeBatch(**episodes.arrays(), valid=np.arange(num) % 2 == 0,
                        reject_reason=["" if b % 2 == 0 else f"edge strain {b}" for b in range(num)], seed=7)


def test_allocate_follows_the_schema():
    episodes = Episodes.allocate(2, 6, 9)
    shapes = episode_shapes(2, 6, 9)
    assert list(episodes.arrays()) == list(EPISODE_ARRAYS)
    for name, array in episodes.arrays().items():
        assert array.shape == shapes[name] and array.dtype == EPISODE_ARRAYS[name] and not array.any()
    assert shapes["actions"] == (2, 5, 3) and len(episodes) == 2 and len(Episodes.allocate(0, 6, 9)) == 0


def test_select_and_concat_keep_every_array_and_verdict():
    whole = batch()
    kept = whole.select(whole.valid)  # a boolean mask, as generation keeps the valid episodes
    assert isinstance(kept, EpisodeBatch) and kept.episode_id.tolist() == [10, 12]
    assert kept.valid.all() and kept.reject_reason == ["", ""] and kept.seed == 7
    np.testing.assert_array_equal(kept.positions, whole.positions[[0, 2]])
    again = EpisodeBatch.concat([whole.select([0, 1]), whole.select([2, 3])])
    for name in (*EPISODE_ARRAYS, "valid"):
        np.testing.assert_array_equal(getattr(again, name), getattr(whole, name))
    assert again.reject_reason == whole.reject_reason and again.seed == 7
    rows = Episodes(**whole.arrays()).select(np.array([3, 1]))  # a store's rows: no verdict to carry
    assert type(rows) is Episodes and rows.episode_id.tolist() == [13, 11]
    assert Episodes.concat([rows, rows]).task.tolist() == [0, 1, 0, 1]
