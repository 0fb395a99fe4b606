"""The kernel cache heals: a damaged entry is compiled again, an unwritable cache is no error.

Each test compiles a one-line function through the generated-module machinery of
:mod:`safecbf.control.codegen` (a fraction of a second), in a private cache directory; the
slow test at the end does it once with a real kernel, in fresh processes.
"""

import errno
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from safecbf.control import codegen
from safecbf.control.rows import CONTROLLERS
from safecbf.run.compiled import ROOTS, module_text

TOY = '''
import numpy as np
from safecbf.control import codegen as _codegen
_SPEC = _codegen.PENDING[__name__]
njit = _codegen.njit
CACHE = _SPEC.cache
SHIFT = {shift!r}


@njit(cache=CACHE)
def f(x):
    return x + SHIFT
'''


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """A private cache directory (``SAFECBF_CACHE_DIR``) and a private temporary directory."""
    folder = tmp_path / "cache"
    monkeypatch.setenv(codegen.CACHE_ENV, str(folder))
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    monkeypatch.setattr("tempfile.tempdir", str(scratch))
    return folder


def load(text: str):
    """Import the toy module afresh (a new dispatcher, as in a new process) and call it once."""
    name = codegen.module_name("step", "toy", text, ())
    sys.modules.pop(name, None)
    mod = codegen.generated_module("step", "toy", text, (), None, 0)
    assert mod.f(1.0) == 1.0 + mod.SHIFT
    stats = mod.f.stats
    return mod, len(stats.cache_hits), len(stats.cache_misses)


def toy(request) -> str:
    """The toy module's text, its own for each test (so each notice is new in this process)."""
    return TOY.format(shift=float(abs(hash(request.node.nodeid)) % 10**6))


def notices(capsys) -> list[str]:
    err = capsys.readouterr().err
    return [line for line in err.splitlines() if line.strip()]


def flip(path: Path, where: float = 0.5) -> None:
    data = bytearray(path.read_bytes())
    data[int(len(data) * where)] ^= 0x10
    path.write_bytes(bytes(data))


DAMAGES = {
    "truncated": lambda p: p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 3]),
    "bit-flipped": flip,
    "emptied": lambda p: p.write_bytes(b""),
    "foreign": lambda p: p.write_bytes(b"\x80\x04K\x05."),  # a pickle, not safecbf's
}


@pytest.mark.parametrize("suffix", [".nbc", ".nbi"])
@pytest.mark.parametrize("damage", list(DAMAGES))
def test_a_damaged_entry_is_discarded_and_compiled_again(cache, capsys, request, damage,
                                                         suffix):
    """Before, Numba unpickled the entry and failed (EOFError, UnpicklingError,
    UnicodeDecodeError) in every later process; now the entry is discarded with one line,
    compiled again, and the next process loads it."""
    text = toy(request)
    assert load(text)[1:] == (0, 1)  # compiled
    assert load(text)[1:] == (1, 0)  # loaded from disk
    assert notices(capsys) == []
    (entry,) = (cache / "__pycache__").glob(f"*{suffix}")
    DAMAGES[damage](entry)
    assert load(text)[1:] == (0, 1)  # discarded, compiled again
    said = notices(capsys)
    assert len(said) == 1 and said[0].startswith("safecbf: the kernel cache entry "), said
    assert "discarded, compiling it again" in said[0]
    assert load(text)[1:] == (1, 0)  # saved anew: the next process loads it, silently
    assert notices(capsys) == []


def test_a_damaged_entry_with_a_valid_seal_is_discarded_too(cache, capsys, request,
                                                            monkeypatch):
    """Whatever Numba's rebuilding of a sealed entry raises is a miss, not a failed run."""
    from numba.core import caching

    text = toy(request)
    load(text)

    def broken(self, target_context, payload):
        raise ValueError("cannot rebuild")
    monkeypatch.setattr(caching.CompileResultCacheImpl, "rebuild", broken)
    assert load(text)[1:] == (0, 1)
    said = notices(capsys)
    assert len(said) == 1 and "(ValueError: cannot rebuild)" in said[0], said


def test_a_damaged_generated_module_is_written_again(cache, capsys, request):
    text = toy(request)
    mod, _, _ = load(text)
    path = Path(mod.__file__)
    flip(path, 0.9)  # not UTF-8 any more: reading it as text used to raise
    mod, hits, misses = load(text)
    assert path.read_bytes() == text.encode()
    said = notices(capsys)
    assert said == [f"safecbf: the kernel module {path} was damaged; written again"]
    assert (hits, misses) == (1, 0)  # its text is as before: the compiled code still serves


def test_check_entries_discards_a_damaged_entry_before_anything_loads(cache, capsys, request):
    text = toy(request)
    name = load(text)[0].__name__
    assert codegen.check_entries([name]) == 0
    flip(next((cache / "__pycache__").glob("*.nbc")))
    assert codegen.check_entries([name]) == 1
    said = notices(capsys)
    assert len(said) == 1 and "discarded, it will be compiled again" in said[0], said
    assert load(text)[1:] == (0, 1) and notices(capsys) == []  # a plain miss now



def test_the_report_checks_its_kernels_entries_without_compiling(cache, capsys):
    """``build_report`` calls ``check_cache`` first: a notebook's kernel then never has to say
    that it discarded an entry (its stderr would fail the build)."""
    from safecbf.run.compiled import check_cache

    assert check_cache() == 0  # an empty cache: nothing to check
    folder = cache / "__pycache__"
    folder.mkdir(parents=True)
    name = codegen.module_name("run", "qp2", module_text(), (CONTROLLERS["qp2"].rows, *ROOTS))
    (folder / f"{name}._run-1.py311.1.nbc").write_bytes(b"\x80\x04 half a pickle")
    (folder / f"{name}._run-1.py311.nbi").write_bytes(codegen._sealed(b"whole"))
    (folder / "safecbf_run_someone_else.f-1.py311.1.nbc").write_bytes(b"not ours to judge")
    assert check_cache(["qp2", "qp1"]) == 1
    assert sorted(p.name for p in folder.iterdir()) == [
        f"{name}._run-1.py311.nbi", "safecbf_run_someone_else.f-1.py311.1.nbc"]
    said = notices(capsys)
    assert len(said) == 1 and f"{name}._run-1.py311.1.nbc" in said[0], said


def _left(cache: Path) -> list[str]:
    """What the cache directory holds, relative to it."""
    return sorted(str(p.relative_to(cache)) for p in cache.rglob("*")) if cache.exists() else []


class _FullFile:
    """A file whose writes fail as on a full disk."""

    def __init__(self, f):
        self._f = f

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._f.close()

    def write(self, data):
        raise OSError(errno.ENOSPC, "No space left on device")


def _full_disk_for_modules(monkeypatch):
    def write_bytes(self, data):
        with open(self, "wb"):  # the file is made, then the disk is full
            raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(Path, "write_bytes", write_bytes)


def _read_only_for_modules(monkeypatch):
    def write_bytes(self, data):
        raise OSError(errno.EROFS, "Read-only file system")
    monkeypatch.setattr(Path, "write_bytes", write_bytes)


@pytest.mark.parametrize("how", ["under-a-file", "read-only", "full"])
def test_a_cache_that_cannot_be_written_compiles_in_memory(cache, capsys, request, monkeypatch,
                                                           how):
    """One line, the run goes on, and nothing is left anywhere (before: a two-line
    UserWarning with a source line, and a 28 KB module in a new /tmp/safecbf-kernel-*)."""
    import tempfile

    text = toy(request)
    if how == "under-a-file":
        cache.parent.joinpath("file").write_text("")
        monkeypatch.setenv(codegen.CACHE_ENV, str(cache.parent / "file" / "sub"))
    elif how == "read-only":  # as root, a mode does not stop a write: the error is injected
        _read_only_for_modules(monkeypatch)
    else:
        _full_disk_for_modules(monkeypatch)
    mod, hits, misses = load(text)
    assert (hits, misses) == (0, 1) and mod.f.stats.cache_path is None
    said = notices(capsys)
    assert len(said) == 1 and said[0].startswith(
        f"safecbf: cannot write the kernel cache in {codegen.cache_dir()} ("), said
    assert "compiling in memory, for this process only" in said[0]
    assert _left(cache) == []
    assert os.listdir(tempfile.gettempdir()) == []


def test_a_cache_full_when_saving_compiled_code(cache, capsys, request, monkeypatch):
    """The module is written but its compiled code is not: one line, the run goes on, and
    no partial entry stays (before: the run failed after compiling)."""
    import builtins

    def full(path, mode="r"):
        return _FullFile(builtins.open(path, mode))
    monkeypatch.setattr(codegen, "open", full, raising=False)
    text = toy(request)
    mod, hits, misses = load(text)
    assert (hits, misses) == (0, 1)
    said = notices(capsys)
    assert len(said) == 1 and "(No space left on device); compiling in memory" in said[0]
    assert _left(cache) == ["__pycache__", Path(mod.__file__).name]
    monkeypatch.delattr(codegen, "open")
    assert load(text)[1:] == (0, 1)  # room again: compiled and kept
    assert load(text)[1:] == (1, 0)


def test_a_read_only_cache_still_serves_what_it_holds(cache, capsys, request, monkeypatch):
    text = toy(request)
    load(text)
    _read_only_for_modules(monkeypatch)
    monkeypatch.setattr("numba.core.caching.tempfile.TemporaryFile",
                        lambda **kw: (_ for _ in ()).throw(OSError(errno.EROFS, "Read-only")))
    assert load(text)[1:] == (1, 0)
    assert notices(capsys) == []


@pytest.mark.slow
def test_a_damaged_kernel_heals_in_the_next_process(tmp_path):
    """The real compiled run: its entry bit-flipped, the next ``simulate`` says so in one
    line and runs; the one after loads the healed entry without a word."""
    code = textwrap.dedent("""
        from safecbf import simulate
        from safecbf.model.scenarios import paper
        from safecbf.run.compiled import run_kernels
        r = simulate(paper('fig3').replace(T=0.01), 'qp2')
        s = run_kernels('qp2').run_serial.stats
        print(r.steps_completed, len(s.cache_hits), len(s.cache_misses))
        """)
    env = dict(os.environ, SAFECBF_CACHE_DIR=str(tmp_path / "cache"))

    def run():
        done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                              env=env, timeout=600)
        assert done.returncode == 0, done.stderr
        return done.stdout.split(), done.stderr.strip().splitlines()

    assert run() == (["10", "0", "1"], [])
    (entry,) = (tmp_path / "cache" / "__pycache__").glob("*._run-*.nbc")
    flip(entry)
    out, err = run()
    assert out == ["10", "0", "1"] and len(err) == 1, err
    assert err[0].startswith("safecbf: the kernel cache entry safecbf_run_qp2_")
    assert run() == (["10", "1", "0"], [])
