"""What a process killed outright left is removed by the next one, and nothing else."""

import os
import subprocess
import sys

import pytest

from safecbf.files import private_directory, process_exists, remove_leftovers


@pytest.fixture(scope="module")
def dead_pid() -> int:
    """The number of a process that has ended (and been reaped)."""
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    assert not process_exists(proc.pid)
    return proc.pid


def test_process_exists():
    assert process_exists(os.getpid()) and process_exists(1)
    assert not process_exists(0) and not process_exists(-5)


def test_only_a_dead_process_s_leftovers_are_removed(tmp_path, dead_pid):
    dead = tmp_path / f"build.tmp-{dead_pid}-k2j4x9"
    (dead / "records").mkdir(parents=True)
    (dead / "records" / "claim-C1.json").write_text("{}")
    dead_file = tmp_path / f"build.tmp-{dead_pid}-gradebook.csv"
    dead_file.write_text("")
    kept = [tmp_path / f"build.tmp-{os.getpid()}-inuse",  # a process still running
            tmp_path / "build.tmp-abc12345",  # no process number: an older safecbf's, or
            tmp_path / "build.tmp-notes",  # a user's
            tmp_path / f"other.tmp-{dead_pid}-x",  # another prefix
            tmp_path / "build"]
    for path in kept:
        path.mkdir()
    removed = remove_leftovers(tmp_path, "build.tmp-")
    assert sorted(removed) == sorted([dead, dead_file])
    assert sorted(tmp_path.iterdir()) == sorted(kept)
    assert remove_leftovers(tmp_path / "missing", "build.tmp-") == []


def test_a_private_directory_carries_its_process_and_clears_the_dead_ones(tmp_path, dead_pid):
    stale = tmp_path / f"safecbf-kernel-{dead_pid}-abcdefgh"
    stale.mkdir()
    (stale / "kernel.log").write_text("the last words of a killed build's kernel")
    made = private_directory(tmp_path, "safecbf-kernel-")
    assert made.name.startswith(f"safecbf-kernel-{os.getpid()}-") and made.is_dir()
    assert list(tmp_path.iterdir()) == [made]
    again = private_directory(tmp_path, "safecbf-kernel-")  # this process's first: kept
    assert sorted(tmp_path.iterdir()) == sorted([made, again])


def test_the_kernel_cache_removes_a_killed_writers_temporary_files(tmp_path, monkeypatch,
                                                                   dead_pid):
    from safecbf.control import codegen

    monkeypatch.setenv(codegen.CACHE_ENV, str(tmp_path))
    (tmp_path / "__pycache__").mkdir()
    stale = [tmp_path / f".tmp-{dead_pid}-safecbf_step_x_0123.py",
             tmp_path / "__pycache__" / f".tmp-{dead_pid}-1a2b3c4d-safecbf_step_x.f-1.nbi.nbx"]
    for path in stale:
        path.write_text("half written")
    text = ("from safecbf.control import codegen as _codegen\n"
            "_SPEC = _codegen.PENDING[__name__]\n"
            "@_codegen.njit(cache=_SPEC.cache)\ndef f(x):\n    return x + 0.5\n")
    name = codegen.module_name("step", "leftover", text, ())
    sys.modules.pop(name, None)
    mod = codegen.generated_module("step", "leftover", text, (), None, 0)
    assert mod.f(1.0) == 1.5
    assert not any(p.exists() for p in stale)
    assert sorted(p.name for p in tmp_path.rglob("*") if p.name.startswith(".tmp-")) == []
