"""Writing what a user keeps: checked before the work, replaced in one step, made durable.

The rule every writer follows: a destination is checked before any work starts
(:func:`check_destination`: a file we did not write is replaced only when asked, a folder
that cannot be written is refused); the output is written under a temporary name and
renamed into place, so an interrupted write leaves the previous version as it was; what
cannot be written where asked is rescued where it can be (:func:`rescue_path`).
"""

from __future__ import annotations

import os
import shutil
import signal
import tempfile
from collections.abc import Callable
from pathlib import Path

from .errors import DestinationError

__all__ = ["check_destination", "fsync_directory", "rescue_path", "swap_directory"]


def check_destination(path, is_ours: Callable[[Path], bool], what: str,
                      force: bool = False) -> Path:
    """Check, before any work, that ``path`` may be written; return it.

    Parameters
    ----------
    path : str or Path
        The file to write.
    is_ours : callable
        ``is_ours(path)`` is True for an existing file safecbf wrote (one it may replace).
    what : str
        What the file is, for the message (``"sweep table"``).
    force : bool
        Replace an existing file even if safecbf did not write it.

    Returns
    -------
    Path

    Raises
    ------
    DestinationError
        If ``path`` is a directory, an existing file safecbf did not write (unless
        ``force``), or under a file, or the nearest existing folder cannot be written.
    """
    path = Path(path)
    if not str(path).strip() or path.name in ("", ".", ".."):
        raise DestinationError(f"--out {str(path)!r}: expected a file name")
    if path.is_dir():
        raise DestinationError(f"--out {path} is a directory; give the {what}'s file name")
    if path.exists() and not force and not is_ours(path):
        raise DestinationError(f"--out {path} exists and is not a {what} safecbf wrote; "
                               "nothing was touched: choose another name, or --force to "
                               "replace it")
    for folder in (path.parent, *path.parent.parents):
        if folder.exists():
            if not folder.is_dir():
                raise DestinationError(f"--out {path}: {folder} is a file, not a folder")
            if not os.access(folder, os.W_OK | os.X_OK):
                raise DestinationError(f"--out {path}: cannot write in {folder}")
            break
    return path


def rescue_path(name: str) -> Path:
    """Return a new file for output that could not be written where asked.

    The working directory if it can be written, else the temporary directory; the name is
    ``name`` with a number added if a file of that name exists.

    Parameters
    ----------
    name : str
        File name (no folder).

    Returns
    -------
    Path
    """
    for folder in (Path.cwd(), Path(tempfile.gettempdir())):
        if os.access(folder, os.W_OK | os.X_OK):
            break
    stem, suffix = Path(name).stem, Path(name).suffix
    candidate, k = folder / name, 1
    while candidate.exists():
        candidate, k = folder / f"{stem}-{k}{suffix}", k + 1
    return candidate


def fsync_directory(directory: Path) -> None:
    """Make a rename durable (best effort: not every system can open a directory)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def swap_directory(tmp: Path, out: Path) -> None:
    """Put the finished directory ``tmp`` in place of ``out``, with Ctrl-C held off meanwhile.

    The previous ``out``, if any, is moved aside first and deleted only once ``tmp`` is in
    place; if the rename fails it is put back.

    Parameters
    ----------
    tmp : Path
        The finished directory, on the same filesystem as ``out``.
    out : Path
        Where it goes.
    """
    old = None
    masked = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        if out.exists():
            old = Path(tempfile.mkdtemp(prefix=f"{out.name}.old-", dir=out.parent))
            os.rename(out, old / out.name)
        try:
            os.rename(tmp, out)
        except OSError:
            if old is not None:
                os.rename(old / out.name, out)
            raise
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, masked)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
