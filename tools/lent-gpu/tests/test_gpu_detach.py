"""tools/lent-gpu/detach.sh: a job that outlives the call that started it, waited on and collected by later calls."""

import os
import signal
import subprocess
import time
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "detach.sh"
STILL_RUNNING = 75


def _detach(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", str(SCRIPT), *args], capture_output=True, text=True, timeout=timeout)


def test_job_outlives_the_calls_process_group_and_its_files_and_status_come_back(tmp_path):
    job, out = tmp_path / "job", tmp_path / "out"
    marker = job / "result.md"
    # As on the lent machine: the call's whole process group is killed once the call's command returns.
    call = subprocess.Popen(["bash", "-c", f"bash {SCRIPT} start {job} bash -c "
                             f"'sleep 2; echo measured > {marker}; echo progress; exit 3'; sleep 30"],
                            start_new_session=True, stdout=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 20
    while not (job / "pid").exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    os.killpg(call.pid, signal.SIGKILL)
    call.wait()
    assert not marker.exists()  # still running, its caller gone
    result = _detach("wait", str(job), "30", str(out))
    assert result.returncode == 3, result.stdout + result.stderr  # the job's own status
    assert "ended with status 3" in result.stdout
    assert (out / "result.md").read_text() == "measured\n"
    assert (out / "log").read_text() == "progress\n"
    assert (out / "rc").read_text().strip() == "3"


def test_wait_returns_while_it_runs_with_what_it_wrote_and_a_second_start_is_refused(tmp_path):
    job, out = tmp_path / "job", tmp_path / "out"
    started = _detach("start", str(job), "bash", "-c", f"echo step 1; echo partial > {job}/rows.md; sleep 60")
    assert started.returncode == 0, started.stderr
    try:
        deadline = time.monotonic() + 20
        while not (job / "rows.md").exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        result = _detach("wait", str(job), "1", str(out))
        assert result.returncode == STILL_RUNNING
        assert "still runs after 1 s" in result.stdout and "step 1" in result.stdout  # the log's tail
        assert (out / "rows.md").read_text() == "partial\n"
        assert not (out / "rc").exists()
        again = _detach("start", str(job), "true")
        assert again.returncode == 1 and "still runs" in again.stderr  # never two jobs writing one folder
    finally:
        os.killpg(int((job / "pid").read_text()), signal.SIGKILL)  # its own session: the job and its children


def test_bad_input_is_one_line_and_a_nonzero_exit(tmp_path):
    for args, message in [(("wait", str(tmp_path / "none"), "5"), "no job was started"),
                          (("wait", str(tmp_path), "soon"), "must be a whole number"),
                          (("start", str(tmp_path)), "usage"),
                          (("collect",), "usage")]:
        result = _detach(*args)
        assert result.returncode != 0
        assert message in result.stderr and len(result.stderr.strip().splitlines()) == 1
