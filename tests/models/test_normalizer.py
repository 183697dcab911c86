import numpy as np
import pytest
import torch

from models.normalizer import Normalizer


def test_online_accumulation_equals_numpy_mean_and_std():
    rng = np.random.default_rng(0)
    batches = [rng.normal([1.0, -2.0, 0.5], [0.1, 3.0, 1e-3], size=(n, 7, 3)) for n in (4, 9, 2)]
    norm = Normalizer(3)
    for b in batches:
        norm(torch.tensor(b, dtype=torch.float32), accumulate=True)
    data = np.concatenate([b.reshape(-1, 3) for b in batches]).astype(np.float32).astype(np.float64)
    np.testing.assert_allclose(norm.mean.numpy(), data.mean(0), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(norm.std.numpy(), data.std(0), rtol=1e-4)
    assert float(norm.count) == len(data) and int(norm.num_accumulations) == 3
    x = torch.tensor(batches[0], dtype=torch.float32)
    torch.testing.assert_close(norm.inverse(norm.normalize(x)), x, rtol=1e-5, atol=1e-5)


def test_weighted_accumulation_uses_only_selected_rows():
    x = torch.tensor([[1.0], [3.0], [100.0], [5.0]])
    norm = Normalizer(1)
    norm.accumulate(x, weight=torch.tensor([True, True, False, True]))
    assert norm.mean.item() == pytest.approx(3.0) and norm.std.item() == pytest.approx(np.std([1.0, 3.0, 5.0]))


def test_accumulation_stops_after_max_accumulations_and_std_is_clipped():
    norm = Normalizer(2, max_accumulations=2)
    norm.accumulate(torch.ones(5, 2))
    norm.accumulate(torch.ones(5, 2))
    norm.accumulate(torch.full((5, 2), 50.0))  # ignored
    assert norm.mean.tolist() == [1.0, 1.0] and float(norm.count) == 10
    assert norm.std.tolist() == pytest.approx([1e-8, 1e-8])  # constant data: clipped, not 0


def test_identity_before_data_and_set_stats_freezes():
    norm = Normalizer(3)
    x = torch.randn(4, 3)
    torch.testing.assert_close(norm.normalize(x), x)
    norm.set_stats([1.0, 2.0, 3.0], [2.0, 4.0, 0.5])
    torch.testing.assert_close(norm.normalize(torch.tensor([3.0, 6.0, 3.5])), torch.tensor([1.0, 1.0, 1.0]))
    norm.accumulate(torch.randn(10, 3))  # frozen: no effect
    assert norm.mean.tolist() == [1.0, 2.0, 3.0] and norm.stats()["frozen"]


def test_stats_survive_state_dict_round_trip():
    a, b = Normalizer(3), Normalizer(3)
    a.accumulate(torch.randn(20, 3) * 5 + 2)
    b.load_state_dict(a.state_dict())
    assert b.stats() == a.stats()
    b.accumulate(torch.randn(20, 3))  # continues from the loaded moments
    assert float(b.count) == 40


def test_bad_shapes_and_stats_raise():
    norm = Normalizer(3)
    with pytest.raises(ValueError, match="3 channels"):
        norm.normalize(torch.zeros(2, 4))
    with pytest.raises(ValueError, match="finite"):
        norm.set_stats([0.0, 0.0, float("nan")], [1.0, 1.0, 1.0])
