"""Output paths checked before any work: a command never simulates, trains or renders and then fails to write.

Each check raises one ValueError line naming the flag and the part of the path that is in the way.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

from clothsim.fileio import nearest_existing


def check_output_dir(path: str | os.PathLike, flag: str) -> Path:
    """`path` is a directory, or one that can be created (its nearest existing ancestor is a writable directory)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{flag} {path} is a file, not a directory")
    _check_ancestor(path, flag, path)
    return path


def check_output_file(path: str | os.PathLike, flag: str, suffixes: Sequence[str] = ()) -> Path:
    """`path` can be written as a file: not a directory, the right suffix, its directory creatable."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{flag} {path} is a directory; name a file")
    if suffixes and path.suffix.lower() not in suffixes:
        raise ValueError(f"{flag} {path} must end in {' or '.join(suffixes)}")
    _check_ancestor(path.parent, flag, path)
    if path.exists() and not os.access(path, os.W_OK):
        raise ValueError(f"{flag} {path} exists and is not writable")
    return path


def _check_ancestor(directory: Path, flag: str, shown: Path) -> None:
    """The nearest existing ancestor of `directory` (itself included) is a directory this process may write in."""
    ancestor = nearest_existing(directory)
    if ancestor == Path(ancestor.anchor) and ancestor != directory.absolute():
        # a new folder at the filesystem's root is a mistyped path far more often than a wish
        first = directory.absolute().parts[1]
        raise ValueError(f"{flag} {shown}: {ancestor}{first} does not exist; create it first if it is meant")
    if not ancestor.is_dir():
        raise ValueError(f"{flag} {shown}: {ancestor} is a file, not a directory")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise ValueError(f"{flag} {shown}: {ancestor} is not writable")
