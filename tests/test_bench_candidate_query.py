"""bench/candidate_query.py: the candidate query timed part by part, each part finding what collect_candidates finds."""

import re

import numpy as np
import pytest


def test_the_query_is_timed_part_by_part_and_the_parts_agree(tmp_path, bench_script):
    query = bench_script("candidate_query")
    out = tmp_path / "profile-query.md"
    assert query.main(["--device", "cpu", "--batch", "1", "--repeats", "1", "--out", str(out)]) == 0
    text = out.read_text()
    assert re.search(r"^- command: `python \S+ --device cpu --batch 1 --repeats 1 ", text, re.MULTILINE)
    rows = dict(re.findall(r"^\| (walk|test|store|full) \| ([\d.]+) \|", text, re.MULTILINE))
    assert list(rows) == ["walk", "test", "store", "full"] and all(float(v) > 0 for v in rows.values())
    returned, kept = map(float, re.search(r"returned ([\d.]+) points and kept ([\d.]+) candidates", text).groups())
    assert returned > kept > 0  # a folding cloth meets itself, and most points a query returns are rest neighbours


def test_partial_counts_must_equal_collect_candidates(bench_script):
    query = bench_script("candidate_query")
    full = np.array([0, 3, 64])
    query.check_counts(np.array([0, 3, 70]), full.copy(), full, 64)  # over K: the lists keep K, and so does `test`
    with pytest.raises(RuntimeError, match="for 1 particles"):
        query.check_counts(np.array([0, 2, 64]), full.copy(), full, 64)
    with pytest.raises(RuntimeError, match="other candidates"):
        query.check_counts(full.copy(), np.array([1, 3, 64]), full, 64)
