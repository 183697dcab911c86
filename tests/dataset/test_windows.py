import numpy as np
import pytest

from dataset.windows import H_FUTURE, K_HIST, WINDOW_FRAMES, cut_window, window_index, window_starts


def test_window_constants_match_the_paper():
    assert (K_HIST, H_FUTURE, WINDOW_FRAMES) == (3, 5, 8)


@pytest.mark.parametrize("frames,stride", [(8, 1), (12, 2), (38, 2), (38, 3), (20, 7)])
def test_window_index_covers_exactly_the_valid_starts(frames, stride):
    brute = {(e, s) for e in range(3) for s in range(frames) if s + WINDOW_FRAMES <= frames and s % stride == 0}
    index = window_index(3, frames, stride)
    assert index.dtype == np.int64 and index.shape[1] == 2
    assert len(index) == len(brute) == len({tuple(r) for r in index.tolist()})
    assert {tuple(r) for r in index.tolist()} == brute


def test_paper_episode_length_gives_sixteen_windows_at_stride_two():
    # 38 frames, stride 2 -> 16 windows; 24,822 train episodes -> ~400k windows as in the paper
    assert len(window_starts(38, 2)) == 16


def test_cut_window_follows_the_design_contract():
    pos = np.arange(12)[:, None, None] * np.ones((12, 2, 3))  # frame f has value f
    act = np.arange(11)[:, None] * np.ones((11, 3))
    hist, future, actions = cut_window(pos, act, start=4)
    assert hist[:, 0, 0].tolist() == [4, 5, 6]
    assert future[:, 0, 0].tolist() == [7, 8, 9, 10, 11]
    assert actions[:, 0].tolist() == [6, 7, 8, 9, 10]  # a_t .. a_{t+H-1} with t = s + K - 1 moves frame t -> t+1


def test_bad_window_arguments():
    with pytest.raises(ValueError, match="stride"):
        window_starts(38, 0)
    with pytest.raises(ValueError, match="needs K\\+H"):
        window_starts(7, 1)
