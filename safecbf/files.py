"""Writing what a user keeps: a file or a directory replaced in one step, and made durable.

Every writer of the project (result files, the report, the course) puts its output in place
with these functions, so that an interrupted write leaves the previous version as it was.
"""

from __future__ import annotations

import os
import shutil
import signal
import tempfile
from pathlib import Path

__all__ = ["fsync_directory", "swap_directory"]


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
