"""Run a notebook as Jupyter does, and fail on anything a reader would see as an error.

Both the test suite and the report build execute the classroom notebooks through
:func:`run_notebook`, so what the tests check is what a reader gets: figures rendered by the
inline backend (a mathtext error in a legend shows up at that moment, not earlier), and every
output inspected. A cell that raises, an error output that did not stop the cell (IPython
shows a failing figure formatter that way), and any text on stderr all stop the run with a
:class:`NotebookError` naming the notebook and the cell, counted from 1 as a reader counts.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import threading
from pathlib import Path

from ..errors import SafeCBFError
from ..files import private_directory
from ..study.records import HEADLESS_ENV, RECORD_DIR_ENV

__all__ = ["INLINE_BACKEND", "NotebookError", "RunningKernels", "first_problem", "kernel_target",
           "run_notebook"]

#: The backend Jupyter uses: figures become PNG outputs of the cell that shows them.
INLINE_BACKEND = "module://matplotlib_inline.backend_inline"
_ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")


class NotebookError(SafeCBFError):
    """A notebook failed: a cell raised, showed an error, wrote to stderr, or the kernel died.

    Parameters
    ----------
    message : str
        One line: the notebook, the cell (counted from 1) and what went wrong.
    notebook : str
        The notebook's file name.
    cell : int or None
        The failing cell, counted from 1 (None when no cell was running).
    """

    def __init__(self, message: str, notebook: str, cell: int | None):
        super().__init__(message)
        self.notebook, self.cell = notebook, cell


class RunningKernels:
    """The kernels of notebooks running in other threads, so that one call stops them all.

    The report runs several notebooks at once, each :func:`run_notebook` in a thread of its
    own. A thread waiting on its kernel cannot be interrupted, but its kernel can be ended:
    :meth:`stop` kills every kernel registered, and every kernel registered after it. A
    kernel registers once it is ready (before its first cell), so one still starting is
    killed when it gets there. A local kernel leads a session of its own, and :meth:`stop`
    kills that whole process group: the kernel and what it started (a sweep's workers, say;
    a process that made a session of its own escapes). Another kind of kernel is killed
    alone. A signal, not a request to the kernel, so it works while a cell computes; the
    waiting :func:`run_notebook` then fails (the kernel died) within a second or so, or
    about five before the first cell.
    """

    def __init__(self):
        self._lock = threading.Lock()
        self._targets: dict[int, tuple[int, bool]] = {}  # run -> (pid, its whole group)
        self.stopped = False

    def add(self, key: int, target: tuple[int, bool] | None) -> None:
        """Register the kernel of run ``key``: ``(pid, group)`` (:func:`kernel_target`).

        A kernel registered after :meth:`stop` is killed at once. None (a kernel whose
        process is unknown) registers nothing: that run cannot be stopped, only waited for.
        """
        if target is None:
            return
        with self._lock:
            self._targets[key] = target
            stopped = self.stopped
        if stopped:
            _kill(target)

    def discard(self, key: int) -> None:
        """Forget the kernel of run ``key``, which ended."""
        with self._lock:
            self._targets.pop(key, None)

    def stop(self) -> None:
        """Kill every registered kernel, and every kernel registered from now on."""
        with self._lock:
            self.stopped = True
            targets = list(self._targets.values())
        for target in targets:
            _kill(target)


def _kill(target: tuple[int, bool]) -> None:
    pid, group = target
    with contextlib.suppress(OSError):  # gone already
        if group:
            os.killpg(pid, signal.SIGKILL)
        else:
            os.kill(pid, signal.SIGKILL)


def kernel_target(provisioner) -> tuple[int, bool] | None:
    """Return what :meth:`RunningKernels.stop` kills for a kernel: ``(pid, whole_group)``.

    The whole process group only when the kernel leads it (its group's id is its pid, as
    jupyter_client's local kernels, started in a session of their own) and it is not this
    process's group; otherwise the kernel's process alone. None when there is no pid.
    """
    pid = getattr(provisioner, "pid", None)
    if not isinstance(pid, int) or pid <= 1 or pid == os.getpid():
        return None
    group = getattr(provisioner, "pgid", None)
    return pid, group == pid and group != os.getpgrp()


def plain(text: str) -> str:
    """Return ``text`` without ANSI colour codes.

    Parameters
    ----------
    text : str
        Text, possibly coloured by IPython.

    Returns
    -------
    str
    """
    return _ANSI.sub("", text)


def _one_line(text: str) -> str:
    return " ".join(line.strip() for line in plain(text).splitlines() if line.strip())


def _last_line(text: str) -> str:
    lines = [line.strip() for line in plain(text).strip().splitlines() if line.strip()]
    return lines[-1] if lines else ""


def first_problem(nb) -> tuple[int, str] | None:
    """Find the first cell whose outputs show an error or stderr text.

    Parameters
    ----------
    nb : nbformat.NotebookNode
        An executed notebook.

    Returns
    -------
    (int, str) or None
        The cell (counted from 1) and a one-line description, or None when all is clean.
    """
    for index, cell in enumerate(nb.cells, 1):
        for out in cell.get("outputs", []):
            if out.get("output_type") == "error":
                return index, f"{out.get('ename', 'Error')}: {_one_line(out.get('evalue', ''))}"
            if out.get("output_type") == "stream" and out.get("name") == "stderr":
                return index, f"wrote to stderr: {_last_line(out.get('text', ''))}"
    return None


def run_notebook(path, record_dir=None, timeout: int = 600,
                 kernels: RunningKernels | None = None):
    """Execute ``path`` in a fresh kernel, as Jupyter would, and check every output.

    Parameters
    ----------
    path : str or Path
        The notebook.
    record_dir : str or Path, optional
        Where the notebook's checks write their records (see :mod:`safecbf.study.analysis`);
        None: they write nothing.
    timeout : int
        Seconds allowed per cell.
    kernels : RunningKernels, optional
        Where this run registers its kernel once started, so that another thread can stop
        it (:meth:`RunningKernels.stop`).

    Returns
    -------
    nbformat.NotebookNode
        The executed notebook, with its outputs.

    Raises
    ------
    NotebookError
        If a cell raises, times out, shows an error output or writes to stderr, or the kernel
        dies; the message names the notebook and the cell (counted from 1).
    """
    import nbformat
    from nbclient import NotebookClient
    from nbclient.exceptions import CellExecutionError, CellTimeoutError, DeadKernelError

    path = Path(path)
    nb = nbformat.read(path, as_version=4)
    running = {}

    def on_cell_start(cell, cell_index):
        running["index"] = cell_index + 1

    def on_notebook_start(notebook):  # the kernel is up: others may stop it from now on
        if kernels is not None:
            kernels.add(id(client), kernel_target(getattr(client.km, "provisioner", None)))

    # A private directory for the kernel's log (see below), named by this process: those of
    # a build killed outright are removed here.
    scratch = private_directory(None, "safecbf-kernel-")
    client = NotebookClient(nb, timeout=timeout, kernel_name="python3",
                            resources={"metadata": {"path": str(path.parent)}},
                            on_cell_start=on_cell_start, on_notebook_start=on_notebook_start)
    # The kernel gets this process's environment, pointed at the record directory, marked
    # headless (widgets.sliders) and with Jupyter's inline backend (a MPLBACKEND=Agg inherited
    # from a test runner would leave every figure unrendered, and a broken one unnoticed).
    # Only the kernel's copy changes: nothing stays behind in this process after an error or
    # a second Ctrl-C, or reaches the kernel of another thread's run.
    env = {k: v for k, v in os.environ.items() if k != RECORD_DIR_ENV}
    env.update({"MPLBACKEND": INLINE_BACKEND, HEADLESS_ENV: "1"})
    if record_dir is not None:
        env[RECORD_DIR_ENV] = str(record_dir)

    def fail(what: str):
        cell = running.get("index")
        where = f"cell {cell}" if cell is not None else "before its first cell"
        return NotebookError(f"notebook {path.name} failed in {where}: {what}", path.name, cell)

    # Ctrl-C: re-raise it as itself, not as whatever nbclient's teardown of the interrupted
    # kernel raises next (DeadKernelError, AssertionError); this handler serves the moments
    # before and after nbclient's own.
    interrupted = []

    def on_sigint(signum, frame):
        interrupted.append(signum)
        raise KeyboardInterrupt

    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, on_sigint) if main_thread else None
    # The kernel's own stderr (its log) goes to a file: a dying kernel's last words are
    # quoted in the error, and nothing else of it reaches the console (not even its warning
    # that it runs over local TCP without encryption).
    log = open(scratch / "kernel.log", "w+b")  # noqa: SIM115  (closed in finally)
    try:
        client.execute(stdout=log, stderr=log, env=env)
    except BaseException as exc:
        # nbclient replaces SIGINT's handler while it runs: on Ctrl-C (or SIGTERM) it tears
        # the kernel down and leaves this future behind, then fails on the dead kernel.
        if interrupted or getattr(client, "_async_cleanup_kernel_future", None) is not None:
            raise KeyboardInterrupt from None
        if isinstance(exc, CellTimeoutError):
            raise fail(f"the cell ran longer than {timeout} s") from None
        if isinstance(exc, CellExecutionError):
            ename = getattr(exc, "ename", "") or "Error"
            evalue = _one_line(getattr(exc, "evalue", "") or _last_line(str(exc)))
            raise fail(f"{ename}: {evalue}") from None
        if isinstance(exc, DeadKernelError):
            log.seek(0)
            said = _last_line(log.read().decode(errors="replace"))
            raise fail("the kernel died" + (f" ({said})" if said else "")) from None
        raise
    finally:
        if main_thread:
            signal.signal(signal.SIGINT, previous)
        if kernels is not None:
            kernels.discard(id(client))
        _stop_kernel(client)
        log.close()
        shutil.rmtree(scratch, ignore_errors=True)
    problem = first_problem(nb)
    if problem is not None:
        cell, what = problem
        raise NotebookError(f"notebook {path.name} failed in cell {cell}: {what}", path.name,
                            cell)
    return nb


def _stop_kernel(client) -> None:
    """Make sure the kernel process is gone (nbclient may leave it after an interruption)."""
    km = getattr(client, "km", None)
    if km is None:
        return
    with contextlib.suppress(Exception):
        if km.has_kernel:
            from jupyter_core.utils import run_sync

            run_sync(km.shutdown_kernel)(now=True)

