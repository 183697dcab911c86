"""bench/gpu_session.sh: one part per thing it produces, each inside one 10-minute call of the GPU machine."""

import re
import shlex
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "bench" / "gpu_session.sh"
CALL_S, PACK_S = 600, 30  # the device tool's limit per call; what start-up and the last packing may need


def parts() -> dict[str, str]:
    """part -> the body of its `case` branch."""
    case = SCRIPT.read_text().split('case "$part" in', 1)[1].split("\nesac", 1)[0]
    return dict(re.findall(r"^  ([a-z]+)\)(.*?)^    ;;", case, re.MULTILINE | re.DOTALL))


def test_parts_map_one_to_one_to_what_they_produce():
    found = parts()
    assert sorted(found) == ["data", "peers", "run", "sample", "sim", "train"]
    header = SCRIPT.read_text().split("set -u", 1)[0]
    for part in found:
        assert f"gpu_session.sh {part} " in header, f"the header does not describe part {part!r}"
    assert found["run"].strip().splitlines()[-1].strip() == 'exec python3 bench/gpu_run.py "$@"'


def test_every_part_fits_one_call_and_runs_scripts_with_the_options_they_have():
    text = SCRIPT.read_text().replace("\\\n", " ")
    arrays = {f'"${{{name}[@]}}"': value for name, value in re.findall(r"^(\w+)=\((.+)\)$", text, re.MULTILINE)}
    for part, body in parts().items():
        if part == "run":
            continue  # bench/gpu_run.py keeps its own deadline (--deadline)
        pieces = re.findall(r"^\s*piece (\d+) ([\w-]+) (.+)$", body.replace("\\\n", " "), re.MULTILINE)
        assert pieces, part
        assert sum(int(seconds) for seconds, _, _ in pieces) <= CALL_S - PACK_S, part
        for _, _, command in pieces:
            for name, value in arrays.items():
                command = command.replace(name, value)
            words = shlex.split(command)
            script = next(w for w in words if w.startswith("bench/"))
            options = set(re.findall(r'add_argument\("(--[\w-]+)"', (ROOT / script).read_text()))
            unknown = [w for w in words if w.startswith("--") and w not in options]
            assert not unknown, f"{part}: {script} has no option {unknown}"


def test_an_unknown_part_is_one_error_line(tmp_path):
    # python3 on the PATH is this interpreter (it has warp and zarr, as /tmp/site gives the GPU machine's).
    env = {"PATH": f"{Path(sys.executable).parent}:/usr/bin:/bin", "OUT": str(tmp_path), "MPD_COMMIT": "abc1234"}
    result = subprocess.run(["bash", str(SCRIPT), "bench"], cwd=ROOT, capture_output=True, text=True, env=env)
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == ["error: unknown part 'bench': choose sim, data, train, sample, peers or run"]
