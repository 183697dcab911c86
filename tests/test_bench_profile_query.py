"""bench/profile/query.py: the candidate query timed part by part, each part finding what collect_candidates finds."""

import re

import numpy as np
import pytest

from bench.profile import query


def test_the_query_is_timed_part_by_part_and_the_parts_agree(tmp_path):
    out = tmp_path / "profile-query.md"
    assert query.main(["--device", "cpu", "--batch", "1", "--repeats", "1", "--out", str(out)]) == 0
    text = out.read_text()
    assert re.search(r"^- command: `python \S+ --device cpu --batch 1 --repeats 1 ", text, re.MULTILINE)
    rows = dict(re.findall(r"^\| (walk|test|store|full) \| ([\d.]+) \|", text, re.MULTILINE))
    assert list(rows) == ["walk", "test", "store", "full"] and all(float(v) > 0 for v in rows.values())
    returned, kept = map(float, re.search(r"returned ([\d.]+) points and kept ([\d.]+) candidates", text).groups())
    assert returned > kept > 0  # a folding cloth meets itself, and most points a query returns are rest neighbours
    rebuild = dict(re.findall(r"^\| (hash|counting) \| ([\d.]+) \| [\d.]+ \|", text, re.MULTILINE))
    assert list(rebuild) == ["hash", "counting"] and all(float(v) > 0 for v in rebuild.values())


def test_the_two_grids_must_build_the_same_lists():
    from clothsim import SimConfig
    hashed = query.flagged_grid(2, "cpu", 2, SimConfig(), "hash")
    counted = query.flagged_grid(2, "cpu", 2, SimConfig(), "counting")
    seconds = query.time_rebuilds(hashed, counted, 1)  # builds both and checks them
    assert set(seconds) == {(g, e) for g in ("hash", "counting") for e in query.DUE_EVERY}
    flags = np.ones(2, np.int32)
    lists = counted.candidates.numpy().reshape(-1, 64)
    first = int(np.flatnonzero(counted.candidate_count.numpy())[0])
    lists[first, 0] += 1  # one candidate changed
    counted.candidates.assign(lists.ravel())
    with pytest.raises(RuntimeError, match="other candidate lists than the hash grid for 1 particles"):
        query.check_lists(hashed, counted, flags)


def test_partial_counts_must_equal_collect_candidates():
    full = np.array([0, 3, 64])
    query.check_counts(np.array([0, 3, 70]), full.copy(), full, 64)  # over K: the lists keep K, and so does `test`
    with pytest.raises(RuntimeError, match="for 1 particles"):
        query.check_counts(np.array([0, 2, 64]), full.copy(), full, 64)
    with pytest.raises(RuntimeError, match="other candidates"):
        query.check_counts(full.copy(), np.array([1, 3, 64]), full, 64)
