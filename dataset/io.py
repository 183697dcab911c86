"""Small atomic-write helpers shared by every writer of text files (dataset, pipeline, bench)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from clothsim.fileio import write_atomically


def write_text_atomic(path: Path, text: str) -> None:
    """Write text to a temporary file beside `path`, then rename it over `path` (mode as for open(): the umask)."""
    write_atomically(path, lambda tmp: tmp.write_text(text))


def write_json_atomic(path: Path, data: Any) -> None:
    """Write JSON (indented, sorted keys) atomically."""
    write_text_atomic(path, json.dumps(data, indent=2, sort_keys=True) + "\n")


def read_json(path: Path, what: str) -> dict:
    """Parse a JSON file, turning absence and corruption into one-line user errors."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist ({what})")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path} is corrupted ({what}): {exc.msg} at line {exc.lineno}") from exc
    if not isinstance(data, dict):
        raise ValueError(f"{path} is not a JSON object ({what})")
    return data
