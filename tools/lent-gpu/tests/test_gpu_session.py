"""tools/lent-gpu/session.sh: one part per thing it produces, each inside one 10-minute call of the GPU machine."""

import re
import shlex
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]
SCRIPT = ROOT / "tools" / "lent-gpu" / "session.sh"
CALL_S, PACK_S = 600, 30  # the device tool's limit per call; what start-up and the last packing may need


def parts() -> dict[str, str]:
    """part -> the body of its `case` branch."""
    case = SCRIPT.read_text().split('case "$part" in', 1)[1].split("\nesac", 1)[0]
    return dict(re.findall(r"^  ([a-z]+)\)(.*?)^    ;;", case, re.MULTILINE | re.DOTALL))


def test_parts_map_one_to_one_to_what_they_produce():
    found = parts()
    assert sorted(found) == ["data", "engine", "peers", "run", "sample", "sim", "train"]
    header = SCRIPT.read_text().split("set -u", 1)[0]
    for part in found:
        assert f"session.sh {part} " in header, f"the header does not describe part {part!r}"
    assert found["run"].strip().splitlines()[-1].strip() == 'exec python3 tools/lent-gpu/run.py "$@"'


def test_every_part_fits_one_call_and_runs_scripts_with_the_options_they_have():
    text = SCRIPT.read_text().replace("\\\n", " ")
    arrays = {f'"${{{name}[@]}}"': value for name, value in re.findall(r"^(\w+)=\((.+)\)$", text, re.MULTILINE)}
    for part, body in parts().items():
        if part == "run":
            continue  # tools/lent-gpu/run.py keeps its own deadline (--deadline)
        pieces = re.findall(r"^\s*piece (\d+) ([\w-]+) (.+)$", body.replace("\\\n", " "), re.MULTILINE)
        assert pieces, part
        assert sum(int(seconds) for seconds, _, _ in pieces) <= CALL_S - PACK_S, part
        for _, _, command in pieces:
            for name, value in arrays.items():
                command = command.replace(name, value)
            words = shlex.split(command)
            script = ROOT / words[words.index("-m") + 1].replace(".", "/")  # a module, or a package's folder
            sources = sorted(script.glob("*.py")) if script.is_dir() else [script.with_suffix(".py")]
            options = {o for s in sources for o in re.findall(r'add_argument\("(--[\w-]+)"', s.read_text())}
            unknown = [w for w in words if w.startswith("--") and w not in options]
            assert not unknown, f"{part}: {script} has no option {unknown}"


def test_an_unknown_part_is_one_error_line(tmp_path):
    # python3 on the PATH is this interpreter (it has warp and zarr, as /tmp/site gives the GPU machine's).
    env = {"PATH": f"{Path(sys.executable).parent}:/usr/bin:/bin", "OUT": str(tmp_path), "MPD_COMMIT": "abc1234"}
    result = subprocess.run(["bash", str(SCRIPT), "bench"], cwd=ROOT, capture_output=True, text=True, env=env)
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == ["error: unknown part 'bench': choose sim, data, engine, train, sample, peers or run"]


PIECES = ROOT / "tools" / "lent-gpu" / "pieces.sh"


def _pieces(tmp_path, body: str, timeout: float = 60) -> subprocess.CompletedProcess:
    """Run `body` in a shell that sourced tools/lent-gpu/pieces.sh, in a folder holding results/first.md."""
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "first.md").write_text("first\n")
    (tmp_path / "out").mkdir()
    script = f'set -u\nOUT={shlex.quote(str(tmp_path / "out"))}\npart=t\nsource {shlex.quote(str(PIECES))}\n{body}\n'
    return subprocess.run(["bash", "-c", script], cwd=tmp_path, capture_output=True, text=True, timeout=timeout)


def _packed(tmp_path) -> dict[str, str]:
    import tarfile

    with tarfile.open(tmp_path / "out" / "results-t.tgz") as tar:
        return {m.name: tar.extractfile(m).read().decode() for m in tar.getmembers() if m.isfile()}


def test_a_piece_still_running_is_packed_with_what_it_wrote_so_far(tmp_path):
    # the piece writes a stage, then hangs past its timeout; the packer (every second) packed the stage meanwhile
    body = ('start_packer 1\n'
            'piece 4 slow bash -c "echo stage one > results/second.md; sleep 30"\n'
            'cp "$OUT/results-t.tgz" "$OUT/after.tgz"; exit $status')
    result = _pieces(tmp_path, body)
    assert result.returncode == 124  # timeout's code: the part fails, it does not hang
    assert "gpu_session: exit 124 after at most 4 s" in (tmp_path / "out" / "slow.log").read_text()
    assert _packed(tmp_path) == {"results/first.md": "first\n", "results/second.md": "stage one\n"}
    assert not list((tmp_path / "out").glob(".results-*"))  # no half-written pack left beside it


def test_the_shell_exiting_mid_pack_waits_for_that_pack_to_be_whole(tmp_path):
    # a pack slow enough (1 s) that the shell exits while one is being written: it must finish, not be left as .tmp
    body = ('pack() { local tmp="$OUT/.results-$part.$BASHPID.tmp"; echo partial > "$tmp"; sleep 1; '
            'echo whole > "$tmp" && mv "$tmp" "$OUT/results-$part.tgz"; }\n'
            'start_packer 0.2\n'
            'sleep 0.6; exit 0')
    result = _pieces(tmp_path, body)
    assert result.returncode == 0, result.stderr
    assert not list((tmp_path / "out").glob(".results-*"))
    assert (tmp_path / "out" / "results-t.tgz").read_text() == "whole\n"


def test_pieces_that_succeed_leave_status_zero_and_the_packer_ends_with_the_shell(tmp_path):
    body = ('start_packer 1\n'
            'piece 10 quick bash -c "echo done > results/second.md"\n'
            'echo "packer $packer"; exit $status')
    result = _pieces(tmp_path, body, timeout=20)
    assert result.returncode == 0, result.stderr
    assert _packed(tmp_path)["results/second.md"] == "done\n"
    packer = int(result.stdout.split("packer ")[-1])
    for _ in range(50):  # killed at exit (the signal may take a moment to land)
        if subprocess.run(["kill", "-0", str(packer)], capture_output=True).returncode != 0:
            break
        time.sleep(0.1)
    else:
        raise AssertionError(f"the packer {packer} outlived its shell")


def _stubbed_session(tmp_path, *args: str, env: dict | None = None) -> tuple[subprocess.CompletedProcess,
                                                                               list[list[str]]]:
    """session.sh with python3 a stub that logs its arguments (and imports nothing): the commands a part runs."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir(parents=True)
    calls = tmp_path / "calls"
    stub = bin_dir / "python3"
    stub.write_text(f'#!/bin/bash\n[ "$1" = -c ] && exit 0\nprintf "%s\\n" "$*" >> {shlex.quote(str(calls))}\n')
    stub.chmod(0o755)
    env = {"PATH": f"{bin_dir}:/usr/bin:/bin", "OUT": str(tmp_path / "out"), "MPD_COMMIT": "abc1234", **(env or {})}
    result = subprocess.run(["bash", str(SCRIPT), *args], cwd=ROOT, capture_output=True, text=True, env=env,
                            timeout=60)
    lines = calls.read_text().splitlines() if calls.exists() else []
    return result, [line.split() for line in lines]


def test_peers_runs_the_batches_named_and_all_three_by_default(tmp_path):
    result, calls = _stubbed_session(tmp_path / "a", "peers", "1", "1024")
    assert result.returncode == 0, result.stderr
    (words,) = calls
    assert words[:2] == ["-m", "bench.peers"]
    batch = words.index("--batch")
    assert words[batch + 1: batch + 3] == ["1", "1024"] and words[batch + 3].startswith("--")
    result, calls = _stubbed_session(tmp_path / "b", "peers")
    batch = calls[0].index("--batch")
    assert calls[0][batch + 1: batch + 4] == ["1", "1024", "4096"]
    assert (tmp_path / "b" / "out" / "results-peers.tgz").exists()  # packed after the piece
    only = calls[0].index("--only")
    assert calls[0][only + 1:] == ["1", "2", "3", "5", "6", "7", "8", "9", "10", "11"]  # every row but the two that diverge
    result, calls = _stubbed_session(tmp_path / "c", "peers", "4096", env={"PEERS_ONLY": "1 2 5"})
    assert result.returncode == 0, result.stderr
    assert calls[0][calls[0].index("--only") + 1:] == ["1", "2", "5"]


def test_engine_runs_the_simulator_then_generation_of_the_papers_episodes(tmp_path):
    result, calls = _stubbed_session(tmp_path, "engine")
    assert result.returncode == 0, result.stderr
    assert [words[:2] for words in calls] == [["-m", "bench.sim"], ["-m", "bench.data"]]
    assert "4096" in calls[0] and "31034" in calls[1] and "--writer-threads-too" not in calls[1]
