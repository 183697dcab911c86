"""bench/provenance.py: one device name, one provenance block and one section format for every benchmark's results
file, and the committed results files in that format."""

import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from bench import provenance
from pipeline.distributed import cpu_model, device_name

ROOT = Path(__file__).resolve().parents[1]


def test_a_section_is_replaced_in_place_and_the_others_kept(tmp_path):
    path = tmp_path / "bench-sim.md"
    provenance.write_section(path, "A", "## A\nold", "# Title")
    provenance.write_section(path, "H100", "## H100\nfast", "# Title")
    provenance.write_section(path, "A", "## A\nnew", "# Title")
    text = path.read_text()
    assert text.startswith("# Title\n\n<!-- section: A -->\n## A\nnew\n<!-- end section: A -->")
    assert "old" not in text and "fast" in text and text.count("<!-- section: A -->") == 1
    assert text.index("## A") < text.index("## H100")  # a replaced section stays where it was
    provenance.write_section(path, "H100", "## H100\nfaster", "# Title\n\nthe method, as now described")
    text = path.read_text()
    assert text.startswith("# Title\n\nthe method, as now described\n\n<!-- section: A -->")  # preamble renewed
    assert "new" in text and "faster" in text


def test_results_sections_name_the_device_and_carry_the_provenance(tmp_path, monkeypatch):
    monkeypatch.setenv("MPD_COMMIT", "abc1234")
    monkeypatch.setattr(sys, "argv", [str(ROOT / "bench" / "sim.py"), "--device", "cpu", "--note", "two words"])
    path = tmp_path / "r.md"
    title = provenance.write_results(path, "# Bench", "cpu", ["", "size B", ""], "| a |\n|---|\n| 1 |\n")
    cpu = cpu_model()
    assert title == f"{cpu}, size B" == provenance.section_title("cpu", "size B")
    lines = path.read_text().splitlines()
    assert lines[:5] == ["# Bench", "", f"<!-- section: {title} -->", f"## {title}", ""]
    assert lines[5:8] == ["- command: `python -m bench.sim --device cpu --note 'two words'`", "- commit: abc1234",
                          f"- device: {cpu}"]
    assert lines[8].startswith("- date: ") and lines[9].startswith("- versions: python ")
    assert "torch " in lines[9] and lines[10:] == ["", "| a |", "|---|", "| 1 |", f"<!-- end section: {title} -->"]
    provenance.write_results(path, "# Bench", "cpu", ["size B"], "| 2 |", argv=["--again"])  # same key: replaced
    text = path.read_text()
    assert text.count("<!-- section: ") == 1 and "| 2 |" in text and "| 1 |" not in text
    assert "`python -m bench.sim --again`" in text
    monkeypatch.setattr(sys, "argv", [str(ROOT / "bench" / "peers" / "__main__.py"), "--batch", "1"])
    assert provenance.command_line() == "python -m bench.peers --batch 1"  # a package's __main__: the package
    monkeypatch.setattr(sys, "argv", [str(ROOT / "tools" / "lent-gpu" / "run.py"), "--deadline", "5"])
    assert provenance.command_line() == "python tools/lent-gpu/run.py --deadline 5"  # not a module: its path


def test_the_cpu_is_named_by_its_model_and_a_missing_card_is_an_error():
    assert provenance.device_name("cpu") == cpu_model() == device_name(torch.device("cpu"))  # one name everywhere
    assert re.fullmatch(r".+ \(\d+ logical cores\)", cpu_model())
    with pytest.raises(ValueError, match="no CUDA device is visible"):  # the tests hide every GPU
        provenance.device_name("cuda")


def test_steal_share_from_proc_stat_readings():
    assert provenance.steal_share((10, 1000), (15, 1100)) == 0.05
    assert provenance.steal_share(None, (15, 1100)) is None
    assert provenance.steal_share((10, 1000), (10, 1000)) is None
    reading = provenance.cpu_jiffies()
    if reading is not None:  # Linux
        steal, total = reading
        assert 0 <= steal <= total


@pytest.mark.parametrize("path", sorted([*(ROOT / "results").glob("*.md"), *(ROOT / "results" / "studies").glob("*.md")]),
                         ids=lambda p: p.name)
def test_committed_results_files_keep_the_one_section_format(path):
    # A section's key is its heading, so a rerun on the same device and settings replaces it instead of adding one.
    text = path.read_text()
    keys = re.findall(r"^<!-- section: (.+) -->$", text, re.MULTILINE)
    assert len(keys) == len(set(keys)), f"{path.name}: a key appears twice"
    for key in keys:
        assert f"<!-- section: {key} -->\n## {key}\n" in text, f"{path.name}: section {key!r} is not headed by its key"
        assert text.count(f"<!-- end section: {key} -->") == 1, f"{path.name}: section {key!r} is not closed once"
    if keys:  # a bench's file (a note written by hand has none): every heading belongs to a section
        outside = re.sub(r"<!-- section: (.+?) -->.*?<!-- end section: \1 -->", "", text, flags=re.DOTALL)
        assert not re.search(r"^## ", outside, re.MULTILINE), f"{path.name}: a `## ` heading outside every section"


def test_the_commit_is_taken_when_the_benchmark_starts_and_results_files_do_not_make_it_dirty(monkeypatch, tmp_path):
    monkeypatch.delenv("MPD_COMMIT", raising=False)
    at_start = provenance.git_commit()
    assert at_start == provenance.head_commit()
    monkeypatch.setattr(provenance, "ROOT", tmp_path)  # no repository there: "now" changes, the start does not
    assert provenance.head_commit() == "unknown" and provenance.git_commit() == at_start
    repo = tmp_path / "repo"
    (repo / "results").mkdir(parents=True)
    (repo / "bench.py").write_text("a\n")
    (repo / "results" / "r.md").write_text("1\n")
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@t", "-C", str(repo)]
    for args in (["init", "-q"], ["add", "."], ["commit", "-qm", "c"]):
        subprocess.run(git + args, check=True, capture_output=True)
    monkeypatch.setattr(provenance, "ROOT", repo)
    (repo / "results" / "r.md").write_text("2\n")
    assert not provenance.head_commit().endswith("+dirty")  # a rewritten results file is not code
    (repo / "bench.py").write_text("b\n")
    assert provenance.head_commit().endswith("+dirty")
