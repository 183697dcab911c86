"""What a failed command tells its user: one line naming the file and the cause, and the exit code.

A mistake in the input (ValueError / FileNotFoundError from any layer, which carry their own one-line message)
exits 2; the machine refusing (no space, no permission, a file-size limit) or an unexpected failure exits 1; Ctrl-C
exits 130 with how to continue. `mpd` (cli.py) and the torchrun ranks (pipeline.launch) report through it.
"""

from __future__ import annotations

import errno
import shutil
from pathlib import Path

from clothsim.fileio import format_bytes, nearest_existing

EXIT_FAILED, EXIT_INPUT, EXIT_INTERRUPTED = 1, 2, 130

# What an OSError's errno means for the user, and what to do; {f} is the file it names.
OS_CAUSES = {
    errno.ENOSPC: "no space left on device writing {f}",
    errno.EDQUOT: "disk quota exceeded writing {f}",
    errno.EFBIG: "file too large writing {f} (the file-size limit, `ulimit -f`)",
    errno.EACCES: "permission denied: {f}",
    errno.EPERM: "permission denied: {f}",
    errno.EROFS: "read-only file system: {f}",
}
INTERRUPTED = ("interrupted: run the same command again to continue (`mpd generate` and `mpd run` pick up where "
               "they stopped; `mpd train <kind> --resume` continues from the last checkpoint)")


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _free_space(path: str) -> str:
    """' (N MiB free on <dir>)' for the nearest existing directory of `path`, or '' where it cannot be read."""
    directory = nearest_existing(Path(path).absolute().parent)
    try:
        free = shutil.disk_usage(directory).free
    except OSError:
        return ""
    return f" ({format_bytes(free)} free on {directory})"


def failure_line(exc: BaseException) -> tuple[int, str]:
    """(exit code, the one line) for any exception a command raises."""
    if isinstance(exc, KeyboardInterrupt):
        return EXIT_INTERRUPTED, INTERRUPTED
    if isinstance(exc, OSError) and exc.errno is not None:
        name = str(exc.filename) if exc.filename is not None else None
        cause = OS_CAUSES.get(exc.errno)
        if cause is None:
            cause = f"{exc.strerror or _first_line(exc)}: {{f}}"
        line = cause.format(f=name) if name else cause.replace(" writing {f}", "").replace(": {f}", "")
        if exc.errno in (errno.ENOSPC, errno.EDQUOT) and name:
            line += _free_space(name)
        return EXIT_FAILED, line
    if isinstance(exc, (ValueError, OSError)):  # our own one-line messages (ValueError, FileNotFoundError, ...)
        return EXIT_INPUT, _first_line(exc)
    if isinstance(exc, MemoryError):
        return EXIT_FAILED, f"out of memory{': ' + str(exc) if str(exc) else ''}"
    if isinstance(exc, RuntimeError) and "unexpected pos" in str(exc):  # torch's zip writer: a write() failed
        return EXIT_FAILED, f"a checkpoint write failed (no space left or a file-size limit?): {_first_line(exc)}"
    return EXIT_FAILED, f"{type(exc).__name__}: {_first_line(exc)} (MPD_DEBUG=1 shows the traceback)"
