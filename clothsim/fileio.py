"""File writes and reads shared by every layer (this is the lowest one): a crash never leaves half a file, and a
missing or corrupted JSON file is one clear error. `write_atomically` is the one atomic writer; text and JSON go
through it."""

from __future__ import annotations

import json
import os
import secrets
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any


def write_atomically(path: str | os.PathLike, write: Callable[[Path], object]) -> Path:
    """Call write(tmp) on a temporary sibling of `path`, then rename it over `path`.

    The temporary file keeps `path`'s suffix, so writers that pick the format from the extension (savefig, imageio,
    torch.save) behave as for `path` itself; on any failure it is removed and the exception propagates. It is
    created with the mode an ordinary `open(path, "w")` gives (0666 less the umask), so the renamed file is as
    readable by others as any other output (mkstemp's private 0600 would not be)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _create_sibling(path)
    try:
        write(tmp)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        if exc.filename in (None, str(tmp), tmp):  # a failed write() names no file, or only the temporary one
            raise OSError(exc.errno, exc.strerror or str(exc), str(path)) from exc
        raise
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def _create_sibling(path: Path) -> Path:
    """A new empty file `.tmp-<stem>-<random><suffix>` beside `path` (O_EXCL: never someone else's file)."""
    for _ in range(100):
        tmp = path.parent / f".tmp-{path.stem}-{secrets.token_hex(4)}{path.suffix}"
        try:
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))  # the umask applies, as for open()
        except FileExistsError:
            continue
        except OSError as exc:  # no space, no permission: name the file asked for, not the temporary one
            raise OSError(exc.errno, exc.strerror, str(path)) from None
        return tmp
    raise FileExistsError(f"could not create a temporary file beside {path}")


def nearest_existing(path: str | os.PathLike) -> Path:
    """`path` (absolute) if it exists, else its nearest ancestor that does: where it would be created."""
    found = Path(path).absolute()
    while not found.exists() and found != found.parent:
        found = found.parent
    return found


def format_bytes(n: float) -> str:
    """1,234 bytes, 12.3 KiB, 4.5 MiB, 6.7 GiB, 8.9 TiB."""
    for unit in ("bytes", "KiB", "MiB", "GiB"):
        if abs(n) < 1024:
            return f"{n:,.0f} {unit}" if unit == "bytes" else f"{n:,.1f} {unit}"
        n /= 1024
    return f"{n:,.1f} TiB"


def require_free_space(path: str | os.PathLike, need: float, what: str, fits: Callable[[int], str] | None = None,
                       ) -> None:
    """Refuse, before any work, to write `need` bytes under `path` where its filesystem has less free: one
    ValueError line '<what> needs about N under <path> but <dir> has M free', and what fits (`fits(free)`)."""
    where = nearest_existing(path)
    free = shutil.disk_usage(where).free
    if need > free:
        raise ValueError(f"{what} needs about {format_bytes(need)} under {path} but {where} has {format_bytes(free)} "
                         f"free{': ' + fits(free) if fits else ''}")


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """Write `text` to `path` atomically (write_atomically: the mode an ordinary write gives under the umask)."""
    return write_atomically(path, lambda tmp: tmp.write_text(text))


def write_json_atomic(path: str | os.PathLike, data: Any) -> Path:
    """Write JSON (indented, sorted keys) atomically."""
    return write_text_atomic(path, json.dumps(data, indent=2, sort_keys=True) + "\n")


def read_json(path: str | os.PathLike, what: str) -> dict:
    """Parse a JSON object, turning absence and corruption into one-line user errors that say what the file is."""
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
