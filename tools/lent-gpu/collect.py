"""Here, after a `tools/lent-gpu/run.py` call: take what came back and put it where it belongs.

    python3 tools/lent-gpu/collect.py FILES_AT [--config h100]

- the state parts (`state.tgz.NN`) are joined and unpacked into .gpu/state/, what the next call carries when it
  lands on a fresh machine (`carry: [".gpu/state", ...]`);
- the call's record (`call.json`) is appended to results/<name>/calls.jsonl (command, commit, card, stages, steps,
  seconds) and the data fingerprint of the first call is recorded in results/<name>/data-fingerprint.json;
- the run's results (report, JSON, figures), the exported weights of finished stages (bf16, each under 16 MiB) and
  every stage's metrics.jsonl are copied into results/<name>/ to be committed.
"""

from __future__ import annotations

import argparse
import io
import json
import shutil
import sys
import tarfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

MAX_COMMITTED_BYTES = 16 * 2**20


def collect(files_at: Path, name: str, state: Path, out: Path, config: str) -> dict:
    """Unpack the state into `state` (replacing it), record the call, copy results into `out`; returns the record."""
    parts = sorted(Path(files_at).rglob("state.tgz.*"))
    record_path = next(iter(Path(files_at).rglob("call.json")), None)
    if not parts or record_path is None:
        raise FileNotFoundError(f"{files_at} holds no state.tgz.NN / call.json (did the call reach its end?)")
    shutil.rmtree(state, ignore_errors=True)
    state.mkdir(parents=True)
    with tarfile.open(fileobj=io.BytesIO(b"".join(p.read_bytes() for p in parts)), mode="r:gz") as tar:
        tar.extractall(state, filter="data")
    out.mkdir(parents=True, exist_ok=True)
    record = json.loads(record_path.read_text())
    with (out / "calls.jsonl").open("a") as fh:
        fh.write(json.dumps(record) + "\n")
    fp = out / "data-fingerprint.json"
    if record.get("data_fingerprint") and not fp.is_file():
        fp.write_text(json.dumps({"fingerprint": record["data_fingerprint"], "config": config,
                                  "commit": record.get("commit"), "device": record.get("device"),
                                  "what": "dataset.inspect.fingerprint of runs/<name>/data/splits"}, indent=1) + "\n")
    if (state / "results").is_dir():
        shutil.copytree(state / "results", out, dirs_exist_ok=True)
    for kind_dir in sorted((state / "checkpoints").glob("*")):
        if not kind_dir.is_dir():
            continue
        (out / "metrics").mkdir(exist_ok=True)
        if (kind_dir / "metrics.jsonl").is_file():
            shutil.copy(kind_dir / "metrics.jsonl", out / "metrics" / f"{kind_dir.name}.jsonl")
        last = kind_dir / "last.pt"
        if last.is_file() and last.stat().st_size <= MAX_COMMITTED_BYTES:
            from pipeline.checkpoint import load_file

            if load_file(last).get("finished"):
                (out / "checkpoints").mkdir(exist_ok=True)
                shutil.copy(last, out / "checkpoints" / f"{kind_dir.name}.pt")
    return record


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("files_at", type=Path)
    parser.add_argument("--config", default="h100")
    args = parser.parse_args()
    from pipeline.config import load_config

    name = load_config(args.config).name
    state, out = ROOT / ".gpu" / "state", ROOT / "results" / name
    try:
        record = collect(args.files_at, name, state, out, args.config)
    except FileNotFoundError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"state -> {state}; results -> {out}; stages: "
          + ", ".join(f"{s['stage']}" + (f" ({s.get('to_step')})" if "to_step" in s else "") for s in record["stages"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
