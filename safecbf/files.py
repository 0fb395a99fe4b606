"""Writing what a user keeps: checked before the work, replaced in one step, made durable.

The rule every writer follows: a destination is checked before any work starts
(:func:`check_destination`: a file we did not write is replaced only when asked, a folder
that cannot be written is refused); the output is written under a temporary name and
renamed into place, so an interrupted write leaves the previous version as it was; what
cannot be written where asked is rescued where it can be (:func:`rescue_path`). A temporary
directory carries the number of the process that made it (:func:`private_directory`), so
that what a process killed outright (SIGKILL, a power cut) left behind is found and removed
by the next one, once that process no longer exists (:func:`remove_leftovers`).
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import tempfile
from collections.abc import Callable
from pathlib import Path

from .errors import DestinationError

__all__ = ["check_destination", "fsync_directory", "private_directory", "process_exists",
           "remove_leftovers", "rescue_path", "scratch_directory", "swap_directory"]


def check_destination(path, is_ours: Callable[[Path], bool], what: str,
                      force: bool = False, option: str = "--out",
                      force_option: str = "--force", need_bytes: int = 0) -> Path:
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
    option, force_option : str
        How the caller names the destination and the permission to replace, for the
        message: ``"--out"`` and ``"--force"`` on the command line, ``"path"`` and
        ``"overwrite=True"`` in the library.
    need_bytes : int
        The estimated size of what will be written: refused if the filesystem of the nearest
        existing folder has less free space (0: not checked).

    Returns
    -------
    Path

    Raises
    ------
    DestinationError
        If ``path`` is a directory, an existing file safecbf did not write (unless
        ``force``), or under a file, or the nearest existing folder cannot be written or
        has less than ``need_bytes`` free.
    """
    path = Path(path)
    if not str(path).strip() or not path.name.strip() or path.name in (".", ".."):
        raise DestinationError(f"{option} {str(path)!r}: expected a file name")
    if path.is_dir():
        raise DestinationError(f"{option} {path} is a directory; give the {what}'s file name")
    if path.exists() and not force and not is_ours(path):
        raise DestinationError(f"{option} {path} exists and is not a {what} safecbf wrote; "
                               f"nothing was touched: choose another name, or {force_option} "
                               "to replace it")
    for folder in (path.parent, *path.parent.parents):
        if folder.exists():
            if not folder.is_dir():
                raise DestinationError(f"{option} {path}: {folder} is a file, not a folder")
            if not os.access(folder, os.W_OK | os.X_OK):
                raise DestinationError(f"{option} {path}: cannot write in {folder}")
            free = shutil.disk_usage(folder).free
            if need_bytes > free:
                raise DestinationError(f"{option} {path}: the {what} needs about "
                                       f"{_size(need_bytes)} and {folder} has {_size(free)} "
                                       "free; nothing was written")
            break
    return path


def _size(n: int) -> str:
    """``n`` bytes, readably: ``'1.2 MB'``."""
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= scale:
            return f"{n / scale:.3g} {unit}"
    return f"{n} B"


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
            old = private_directory(out.parent, f"{out.name}.old-")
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


def process_exists(pid: int) -> bool:
    """Whether process ``pid`` exists (on this machine; a zombie still counts).

    Parameters
    ----------
    pid : int
        Process number.

    Returns
    -------
    bool
        False only when the system says there is no such process.
    """
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # another user's, or a system that cannot tell: assume it runs
        return True
    return True


def remove_leftovers(folder, prefix: str, suffix: str = "") -> list[Path]:
    """Remove ``folder/{prefix}{pid}-...{suffix}`` left by processes that no longer exist.

    Only names of that form are touched (what :func:`private_directory` makes, or a
    temporary file named the same way), and only when process ``pid`` has ended: a
    process that was killed outright could not remove its own. A name without a process
    number, or of a process still running, is left as it is.

    Parameters
    ----------
    folder : str or Path
        Where to look.
    prefix : str
        The names' start, before the process number.
    suffix : str
        The names' end.

    Returns
    -------
    list of Path
        What was removed.
    """
    pattern = re.compile(rf"{re.escape(prefix)}(\d+)-.*{re.escape(suffix)}", re.S)
    removed = []
    try:
        entries = list(Path(folder).iterdir())
    except OSError:
        return removed
    for entry in entries:
        match = pattern.fullmatch(entry.name)
        if match is None or process_exists(int(match.group(1))):
            continue
        with contextlib.suppress(OSError):
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry)
            else:
                entry.unlink()
            removed.append(entry)
    return removed


def private_directory(parent, prefix: str) -> Path:
    """Make a new directory ``parent/{prefix}{pid}-XXXXXXXX``, first removing dead ones'.

    The leftovers of processes that ended without removing theirs (:func:`remove_leftovers`
    with the same prefix) go first; the new directory carries this process's number, so
    that the next process can tell whether it is still in use.

    Parameters
    ----------
    parent : str or Path
        Where (default of :func:`tempfile.mkdtemp` if None).
    prefix : str
        The name's start.

    Returns
    -------
    Path
        The new directory (private to this user, as :func:`tempfile.mkdtemp` makes it).
    """
    parent = Path(tempfile.gettempdir() if parent is None else parent)
    remove_leftovers(parent, prefix)
    return Path(tempfile.mkdtemp(prefix=f"{prefix}{os.getpid()}-", dir=parent))


@contextlib.contextmanager
def scratch_directory(prefix: str, parent=None):
    """Make a :func:`private_directory` for the ``with`` block; remove it, and all in it, after.

    Parameters
    ----------
    prefix : str
        The name's start.
    parent : str or Path, optional
        Where (default: the temporary directory).

    Yields
    ------
    Path
    """
    path = private_directory(parent, prefix)
    try:
        yield path
    finally:
        shutil.rmtree(path, ignore_errors=True)
