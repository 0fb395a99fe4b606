"""Result files that cannot disagree, and partial work that survives every failure."""

import json
import os
import signal
import subprocess
import sys
import threading
import time
import zipfile

import numpy as np
import pytest

import safecbf.run.driver as D
import safecbf.run.progress as P
import safecbf.run.result_file as RF
from safecbf import ResultFileError, SafeCBFError, SimulationResult, simulate
from safecbf.control.step import StepController
from safecbf.model.scenarios import paper
from safecbf.run.result import recording_bytes


@pytest.fixture(scope="module")
def short():
    return simulate(paper("fig3").replace(T=0.2), "qp2")


def _same(a, b):
    for name in SimulationResult._ARRAYS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert (a.controller, a.solver, a.row_names) == (b.controller, b.solver, b.row_names)


# ----------------------------------------------------------------------------- names
@pytest.mark.parametrize("name", ["run", "run.npz"])
def test_save_with_or_without_suffix_writes_one_npz(tmp_path, short, name):
    path = short.save(tmp_path / name)
    assert path == tmp_path / "run.npz"
    assert [p.name for p in tmp_path.iterdir()] == ["run.npz"]
    for given in ("run", "run.npz", str(tmp_path / "run")):
        _same(SimulationResult.load(tmp_path / given if given != str(tmp_path / "run")
                                    else given), short)


def test_save_refuses_a_json_name(tmp_path, short):
    with pytest.raises(ResultFileError, match=r"x\.json: a result is saved as one \.npz") as e:
        short.save(tmp_path / "x.json")
    assert isinstance(e.value, ValueError) and e.value.path == tmp_path / "x.json"
    assert list(tmp_path.iterdir()) == []


def test_file_is_self_describing(tmp_path, short):
    path = short.save(tmp_path / "r")
    with zipfile.ZipFile(path) as zf:
        header = json.loads(zf.read("safecbf.json"))
        members = set(zf.namelist())
    assert header["format"] == "safecbf.SimulationResult" and header["format_version"] == 2
    assert header["checksum"].startswith("sha256:") and header["record"] == "states"
    stored = {"t", "x1", "x2", "leader", "leader_velocity", "w", "delta", "status", "step_time",
              "p", "v", "q", "gamma", "metrics_acc", "metrics_series", "metrics_first"}
    assert members == {"safecbf.json"} | {f"{k}.npy" for k in stored}  # nothing recomputable
    assert header["arrays"]["x1"] == {"dtype": "<f8", "shape": list(short.x1.shape)}
    assert header["metadata"]["provenance"] == paper("fig3").provenance
    assert header["summary"]["steps"] == 200
    # np.load reads the arrays too: the file is an ordinary .npz
    with np.load(path) as data:
        np.testing.assert_array_equal(data["x1"], short.x1)


def test_numpy_in_provenance_is_converted_when_the_scenario_is_built(tmp_path):
    sc = paper("fig3").replace(T=0.01, provenance={"p": np.float64(3.0), "v": np.arange(2),
                                                    "ok": "paper"})
    assert sc.provenance == {"p": 3.0, "v": [0, 1], "ok": "paper"}
    assert type(sc.provenance["p"]) is float
    back = SimulationResult.load(simulate(sc, "qp2").save(tmp_path / "r"))
    assert back.metadata["provenance"] == {"p": 3.0, "v": [0, 1], "ok": "paper"}


def test_metadata_a_user_adds_that_json_cannot_store_fails_before_writing(tmp_path, short):
    old = short.save(tmp_path / "r").read_bytes()
    short.metadata["mine"] = object()
    try:
        with pytest.raises(ResultFileError, match="JSON cannot store.*nothing was written"):
            short.save(tmp_path / "r")
    finally:
        del short.metadata["mine"]
    assert (tmp_path / "r.npz").read_bytes() == old
    assert [p.name for p in tmp_path.iterdir()] == ["r.npz"]


# ----------------------------------------------------------------------------- atomic save
def test_a_save_that_fails_midway_leaves_the_old_file_intact(tmp_path, short, monkeypatch):
    path = short.save(tmp_path / "r")
    before = path.read_bytes()
    longer = simulate(paper("fig3").replace(T=0.3), "qp2")
    calls = []

    def failing_writer(zf, member, arr):
        calls.append(member)
        if len(calls) == 5:  # some members are written, then the disk is full
            with zf.open(member, "w") as f:
                f.write(b"\x93NUMPY partial")
            raise OSError(28, "No space left on device")
        with zf.open(member, "w") as f:
            np.lib.format.write_array(f, arr)

    monkeypatch.setattr(RF, "_write_array", failing_writer)
    with pytest.raises(ResultFileError, match="No space left on device; the previous file is "
                                              "unchanged"):
        longer.save(path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["r.npz"]  # no temporary left behind
    _same(SimulationResult.load(path), short)


def test_ctrl_c_during_a_save_leaves_the_old_file_and_no_temporary(tmp_path, short, monkeypatch):
    path = short.save(tmp_path / "r")
    before = path.read_bytes()

    def interrupted(zf, member, arr):
        raise KeyboardInterrupt

    monkeypatch.setattr(RF, "_write_array", interrupted)
    with pytest.raises(KeyboardInterrupt):
        short.save(path)
    assert path.read_bytes() == before and len(list(tmp_path.iterdir())) == 1


def test_save_never_overwrites_a_file_that_is_not_a_result(tmp_path, short):
    """save follows safecbf.files' rule: a user's file is replaced only when asked."""
    thesis = tmp_path / "thesis.npz"
    thesis.write_text("my thesis")
    with pytest.raises(ResultFileError, match=r"^path .*thesis\.npz exists and is not a result "
                                              r"safecbf wrote; nothing was touched: choose "
                                              r"another name, or overwrite=True to replace it$"):
        short.save(thesis)
    assert thesis.read_text() == "my thesis"
    for bad in ("yes", 1, None):
        with pytest.raises(ResultFileError, match=rf"^overwrite = {bad!r}, expected True or "):
            short.save(thesis, overwrite=bad)
    assert thesis.read_text() == "my thesis"
    assert short.save(thesis, overwrite=True) == thesis  # told to: replaced
    assert SimulationResult.load(thesis).steps_completed == short.steps_completed
    assert short.save(thesis) == thesis  # a result safecbf wrote is replaced
    (tmp_path / "d.npz").mkdir()
    with pytest.raises(ResultFileError, match="is a directory"):
        short.save(tmp_path / "d.npz")
    with pytest.raises(ResultFileError, match=r"notes/r\.npz: .*notes is a file, not a folder$"):
        (tmp_path / "notes").write_text("")
        short.save(tmp_path / "notes" / "r")
    for blank in ("", "  ", "runs/ "):
        with pytest.raises(ResultFileError, match="names no file, expected a file name"):
            short.save(blank)


def test_saved_file_has_the_usual_permissions(tmp_path, short):
    umask = os.umask(0o022)
    os.umask(umask)
    mode = short.save(tmp_path / "r").stat().st_mode & 0o777
    assert mode == 0o666 & ~umask


# ----------------------------------------------------------------------------- bad files
def _corrupt_member(path, member):
    """Flip bytes inside one member's compressed data."""
    with zipfile.ZipFile(path) as zf:
        info = zf.getinfo(member)
    data = bytearray(path.read_bytes())
    start = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra)
    for k in range(start + 20, start + 40):
        data[k] ^= 0xFF
    path.write_bytes(bytes(data))


def _rewrite(path, header_change=None, drop=None, swap_from=None):
    """Rewrite a result with its header changed, a member dropped or one array swapped."""
    with zipfile.ZipFile(path) as zf:
        members = {n: zf.read(n) for n in zf.namelist()}
    header = json.loads(members["safecbf.json"])
    if header_change:
        header_change(header)
    members["safecbf.json"] = json.dumps(header).encode()
    if drop:
        del members[drop]
    if swap_from:
        with zipfile.ZipFile(swap_from) as zf:
            members["x1.npy"] = zf.read("x1.npy")
    with zipfile.ZipFile(path, "w") as zf:
        for n, b in members.items():
            zf.writestr(n, b)


def _make_bad(kind, tmp_path, short):
    path = short.save(tmp_path / "r")
    if kind == "missing":
        return tmp_path / "nothing", r"no result file .*nothing or .*nothing\.npz: not found"
    if kind == "directory":
        (tmp_path / "dir").mkdir()
        return tmp_path / "dir", "is a directory"
    if kind == "text":
        p = tmp_path / "notes.npz"
        p.write_text("x1 = 1, 2, 3\n")
        return p, r"not a safecbf result: not an \.npz \(zip\) archive"
    if kind == "foreign npz":
        p = tmp_path / "other.npz"
        np.savez(p, a=np.arange(3))
        return p, r"not a safecbf result: a zip archive without safecbf\.json \(it holds a\.npy"
    if kind == "foreign header":
        _rewrite(path, header_change=lambda h: h.update(format="someone.else"))
        return path, "not a safecbf result: its safecbf.json does not declare format"
    if kind == "truncated":
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2])
        return path, "is truncated or corrupted: its zip archive cannot be opened"
    if kind == "bad crc":
        _corrupt_member(path, "x1.npy")
        return path, r"is truncated or corrupted: member x1\.npy cannot be read"
    if kind == "checksum":
        other = simulate(paper("fig3").replace(T=0.2, x1_0=[-1.7, -1.4, -1.0, -0.6, -0.2]),
                         "qp2").save(tmp_path / "other")
        _rewrite(path, swap_from=other)
        return path, "checksum mismatch .*the arrays are not the ones saved with this metadata"
    if kind == "newer":
        _rewrite(path, header_change=lambda h: h.update(format_version=99))
        return path, "format version 99 by a newer safecbf; this one reads up to version 2"
    if kind == "missing key":
        _rewrite(path, header_change=lambda h: h.pop("controller"))
        return path, r"is incomplete: safecbf\.json lacks \['controller'\]"
    if kind == "missing array":
        _rewrite(path, drop="x1.npy")
        return path, "is incomplete: the array 'x1' is missing"
    if kind in HEADER_EDITS:  # a header edited by hand: each field's type and range
        key, value, match = HEADER_EDITS[kind]
        _rewrite(path, header_change=lambda h: h.update({key: value}))
        return path, match
    raise AssertionError(kind)


#: Edits of one header field -> the message naming the field, the value and what is expected.
HEADER_EDITS = {
    "record_every str": ("record_every", "x", r"record_every = 'x' in safecbf\.json, expected "
                                              r"a whole number >= 1 \(the header was edited"),
    "record_every 0": ("record_every", 0, r"record_every = 0 in .*expected a whole number"),
    "record_every bool": ("record_every", True, r"record_every = True in .*whole number"),
    "record unknown": ("record", "some", r"record = 'some' in .*expected one of \['states', "),
    "row_names int": ("row_names", 5, r"row_names = 5 in safecbf\.json, expected a list of str"),
    "row_names of int": ("row_names", [1, 2], r"row_names = \[1, 2\] in .*a list of str"),
    "metadata str": ("metadata", "x", r"metadata = 'x' in .*expected a mapping"),
    "controller int": ("controller", 5, r"controller = 5 in .*expected a controller's name"),
    "controller empty": ("controller", "", r"controller = '' in .*a controller's name"),
    "solver unknown": ("solver", "fast", r"solver = 'fast' in .*one of \['exact', 'clarabel'\]"),
    "on_infeasible list": ("on_infeasible", ["midpoint"], r"on_infeasible = \['midpoint'\] in "),
    "checksum int": ("checksum", 7, r"checksum = 7 in .*expected 'sha256:' and a hex digest"),
    "arrays entry": ("arrays", {"x1": 3}, r"arrays\['x1'\] = 3 in .*expected \{'dtype'"),
    "arrays shape": ("arrays", {"x1": {"dtype": "<f8", "shape": "5"}}, r"arrays\['x1'\] = "),
}


@pytest.mark.parametrize("kind", ["missing", "directory", "text", "foreign npz",
                                  "foreign header", "truncated", "bad crc", "checksum",
                                  "newer", "missing key", "missing array", *HEADER_EDITS])
def test_every_bad_file_gives_one_clear_error(tmp_path, short, kind):
    path, match = _make_bad(kind, tmp_path, short)
    with pytest.raises(ResultFileError, match=match) as e:
        SimulationResult.load(path)
    assert isinstance(e.value, ValueError) and isinstance(e.value, SafeCBFError)
    assert str(path.name) in str(e.value) and e.value.path is not None
    assert "\n" not in str(e.value)


def test_first_format_pairs_still_load_with_a_warning(tmp_path, short):
    path = tmp_path / "old.npz"
    np.savez_compressed(path, **{k: getattr(short, k) for k in SimulationResult._ARRAYS})
    path.with_suffix(".json").write_text(json.dumps({
        "controller": "qp2", "solver": "exact", "on_infeasible": "midpoint",
        "row_names": list(short.row_names), "metadata": short.metadata}))
    with pytest.warns(UserWarning, match="first result format"):
        back = SimulationResult.load(tmp_path / "old")
    _same(back, short)
    # ... and may be replaced by a save in the current format
    short.save(path)
    assert "safecbf.json" in zipfile.ZipFile(path).namelist()


# ----------------------------------------------------------------------------- partial runs
def _stop_after(n, exc):
    """A StepController.solve that passes ``n`` steps through, then raises ``exc``."""
    real = StepController.solve
    calls = []

    def solve(ctrl, t, x1, x2, x01, x02):
        calls.append(t)
        if len(calls) > n:
            raise exc
        return real(ctrl, t, x1, x2, x01, x02)

    return solve


@pytest.mark.parametrize("exc", [KeyboardInterrupt(), RuntimeError("my controller broke"),
                                 MemoryError()], ids=["ctrl-c", "user error", "memory"])
def test_any_exception_during_simulate_keeps_exactly_the_completed_steps(monkeypatch, exc):
    """The step-by-step path (compiled=False) stops at any step."""
    sc = paper("fig3").replace(T=0.5)
    full = simulate(sc, "qp2", compiled=False)
    monkeypatch.setattr(StepController, "solve", _stop_after(123, exc))
    with pytest.raises(type(exc)) as info:
        simulate(sc, "qp2", compiled=False)
    part = info.value.partial_result
    assert part.w.shape == (123, 5) and part.x1.shape == (124, 5) and part.t[-1] == 0.123
    for name in ("x1", "x2", "w", "u", "delta", "status", "rows_a", "lower", "leader"):
        np.testing.assert_array_equal(getattr(part, name),
                                      getattr(full, name)[: getattr(part, name).shape[0]])
    assert part.metadata["steps_completed"] == 123 and part.metadata["steps_requested"] == 500
    assert part.metadata["complete"] is False
    assert part.metadata["stopped_by"].startswith(type(exc).__name__)
    assert full.metadata["complete"] is True


def test_a_leader_that_fails_midway_is_caught_before_the_run():
    calls = []

    def leader(t):
        calls.append(np.ndim(t))
        return np.cos(t), -np.sin(t)

    sc = paper("fig3").replace(T=0.1, leader=leader)
    simulate(sc, "qp2")
    assert calls[:2] == [0, 1]  # built: a scalar t, then the grid; simulate: the grid


@pytest.mark.parametrize("record", ["states", "full", "summary"])
def test_ctrl_c_between_compiled_chunks_keeps_exactly_the_completed_steps(monkeypatch, record):
    """The compiled run is called in chunks; Ctrl-C (here: in the progress report, which runs
    between chunks) keeps every step of the chunks completed, and their metrics."""
    sc = paper("fig3").replace(T=0.5)
    whole = simulate(sc, "qp2", record="full")
    monkeypatch.setattr(D, "FIRST_CHUNK_AGENT_STEPS", 5 * 37)  # chunks of 37 steps
    monkeypatch.setattr(D, "CHUNK_SECONDS", 0.0)
    calls = []

    def update(bar, k):
        calls.append(k)
        if len(calls) == 3:
            raise KeyboardInterrupt

    monkeypatch.setattr(P.Progress, "update", update)
    with pytest.raises(KeyboardInterrupt) as info:
        simulate(sc, "qp2", record=record)
    part = info.value.partial_result
    assert calls == [37, 74, 111] and part.steps_completed == 111
    assert part.metadata["complete"] is False and part.metadata["engine"] == "compiled"
    if record != "summary":
        for name in ("x1", "x2", "w", "delta", "status", "rows_a", "lower", "u"):
            np.testing.assert_array_equal(getattr(part, name),
                                          getattr(whole, name)[: getattr(part, name).shape[0]])
        assert part.x1.shape == (112, 5)
    ref = simulate(sc, "qp2", steps=111)
    assert part.summary()["violations"] == ref.summary()["violations"]
    assert part.infeasible_steps() == ref.infeasible_steps()
    assert part.tracking_rms() == pytest.approx(ref.tracking_rms(), rel=1e-12)


def test_partial_run_saves_and_loads(tmp_path, monkeypatch):
    sc = paper("fig3").replace(T=0.5)
    monkeypatch.setattr(StepController, "solve", _stop_after(40, KeyboardInterrupt()))
    with pytest.raises(KeyboardInterrupt) as info:
        simulate(sc, "qp2", compiled=False)
    back = SimulationResult.load(info.value.partial_result.save(tmp_path / "part"))
    assert back.w.shape[0] == 40 and back.summary()["steps"] == 40


# ----------------------------------------------------------------------------- memory
def test_a_run_that_cannot_fit_in_memory_is_refused_before_allocating():
    with pytest.raises(ValueError, match=r"T = 1e\+09 s at dt = 0\.001 s, 1,000,000,000,000 "
                                         r"steps for N = 5 agents, needs about .* GB, more "
                                         r"than the .* GB of memory available; simulate fewer "
                                         r"steps .*at most about .* fit\), a shorter T or a "
                                         r"larger dt") as e:
        simulate(paper("fig3").replace(T=1e9), "qp2")
    assert e.value.parameter == "T"
    with pytest.raises(ValueError, match="at dt = 1e-12 s"):
        simulate(paper("fig3").replace(dt=1e-12), "qp2")
    # the few steps asked for do fit
    assert simulate(paper("fig3").replace(T=1e9), "qp2", steps=10).w.shape == (10, 5)


def test_memory_estimate_uses_what_is_available(monkeypatch):
    import safecbf.model.scenario as scenario_module

    monkeypatch.setattr(scenario_module, "available_memory", lambda: 10_000_000)
    with pytest.raises(ValueError, match=r"needs about 0\.04\d* GB, more than the 0\.01 GB.*"
                                         r"record='summary' \(metrics only\) needs about"):
        simulate(paper("fig3"), "qp2", record="full")
    # the metrics alone fit
    assert simulate(paper("fig3"), "qp2", record="summary").steps_completed == 50_000
    monkeypatch.setattr(scenario_module, "available_memory", lambda: None)  # unknown: run
    assert simulate(paper("fig3"), "qp2", steps=3).w.shape == (3, 5)


def test_recording_estimate_covers_what_a_run_allocates():
    import tracemalloc

    simulate(paper("fig3"), "qp2", steps=1)  # compile outside the measurement
    for record, T in (("full", 2.0), ("states", 20.0)):
        tracemalloc.start()
        simulate(paper("fig3").replace(T=T), "qp2", record=record)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        estimate = recording_bytes(5, round(T * 1000), 5, record)
        assert 0.5 * estimate < peak < 1.5 * estimate, (record, peak, estimate)
    assert recording_bytes(5, 2000, 5, "states") < 0.3 * recording_bytes(5, 2000, 5)


# ----------------------------------------------------------------------------- progress
def test_progress_is_reported_by_time_not_by_share(monkeypatch, capsys):
    clock = iter(np.arange(0.0, 1000.0, 0.25))
    monkeypatch.setattr(P.time, "perf_counter", lambda: float(next(clock)))
    bar = P.Progress(10_000, "run", True)
    for k in range(1, 14):
        bar.update(k)
    bar.close()
    lines = capsys.readouterr().err.splitlines()
    # the clock advances 0.25 s a step: 1 s at step 4, then 2 s later at step 12
    assert [ln.split(" (")[0] for ln in lines] == [
        "run: step 4 of 10000", "run: step 12 of 10000", "run: done in 3.5 s"]
    assert "about 2499 s left" in lines[0]


# ----------------------------------------------------------------------------- CLI
def _cli(*args, **kw):
    return subprocess.run([sys.executable, "-m", "safecbf", *args], capture_output=True,
                          text=True, **kw)


def test_cli_checks_out_before_the_run(tmp_path):
    (tmp_path / "afile").write_text("")
    start = time.monotonic()
    r = _cli("simulate", "fig3", "--out", str(tmp_path / "afile" / "x"))
    assert r.returncode == 2 and r.stdout == ""  # nothing was simulated
    assert r.stderr.strip().splitlines() == [
        f"error: --out {tmp_path / 'afile' / 'x.npz'}: {tmp_path / 'afile'} is a file, not a "
        "folder"]
    notes = tmp_path / "notes.npz"
    notes.write_text("keep me")
    r = _cli("simulate", "fig3", "--out", str(notes))
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.strip().splitlines() == [
        f"error: --out {notes} exists and is not a result safecbf wrote; nothing was touched: "
        "choose another name, or --force to replace it"]
    assert notes.read_text() == "keep me"
    for blank in ("", " "):  # an empty --out is refused, not ignored (it saved nothing)
        r = _cli("simulate", "fig3", "--out", blank)
        assert r.returncode == 2 and r.stdout == "", r
        assert r.stderr.strip().splitlines() == [
            f"error: --out {blank!r}: expected a file or directory name"]
    r = _cli("simulate", "fig3", "--T", "0.01", "--out", str(notes), "--force")  # told to
    assert r.returncode == 0 and f"wrote {notes}" in r.stdout, r.stderr
    assert SimulationResult.load(notes).steps_completed == 10
    assert time.monotonic() - start < 60  # a generous bound: no 50 000-step run happened


def test_cli_keeps_a_finished_run_it_could_not_save_where_asked(tmp_path, monkeypatch, capsys):
    """The disk fills during the final save: the run goes to the working directory instead."""
    import errno

    from safecbf.__main__ import main

    real, calls = RF._write_array, []

    def full_once(zf, member, arr):
        calls.append(member)
        if len(calls) == 1:
            raise OSError(errno.ENOSPC, "No space left on device")
        real(zf, member, arr)

    monkeypatch.setattr(RF, "_write_array", full_once)
    here = tmp_path / "cwd"
    here.mkdir()
    monkeypatch.chdir(here)
    out = tmp_path / "runs" / "r.npz"
    assert main(["simulate", "fig3", "--T", "0.01", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and not out.exists()
    assert f"cannot write {out}: No space left on device; nothing written; the result is in " \
        f"{here / 'r.npz'}" in err
    assert SimulationResult.load(here / "r.npz").steps_completed == 10


@pytest.mark.slow
def test_cli_out_directory_gets_the_run_inside(tmp_path):
    r = _cli("simulate", "fig3", "--T", "0.1", "--controller", "qp1", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    inside = tmp_path / "fig3_qp1.npz"
    assert f"wrote {inside}" in r.stdout and not (tmp_path.parent / f"{tmp_path.name}.npz").exists()
    assert SimulationResult.load(inside).steps_completed == 100
    r = _cli("simulate", "fig3", "--T", "0.1", "--out", f"{tmp_path / 'new'}{os.sep}")
    assert r.returncode == 0 and (tmp_path / "new" / "fig3_qp2.npz").is_file(), r.stderr


def test_cli_saves_the_partial_run_when_the_run_fails(tmp_path):
    r = _cli("simulate", "fig2", "--on-infeasible", "raise", "--T", "13", "--out",
             str(tmp_path / "part"))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    (line,) = r.stderr.strip().splitlines()
    assert "qp1 is infeasible for agent(s) [1]" in line
    assert f"11627 of 13000 steps completed (t = 11.627 s), saved to {tmp_path / 'part.npz'}" \
        in line
    assert SimulationResult.load(tmp_path / "part").w.shape[0] == 11627


def test_cli_help_is_plain_text(capsys):
    from safecbf.__main__ import main

    with pytest.raises(SystemExit) as e:
        main(["--help"])
    out = capsys.readouterr().out
    assert e.value.code == 0 and "``" not in out and ":func:" not in out
    assert "python -m safecbf simulate fig3" in out


@pytest.mark.parametrize(("args", "match"), [
    (("simulate", "fig3", "--T", "-1"), "error: T = -1.0, expected"),
    (("simulate", "fig3", "--T", "abc"), "invalid float value: 'abc'"),
    (("simulate", "fig3", "--T", "1e9"), "needs about"),
    (("simulate", "fig3", "--dt", "1e-12"), "needs about"),
    (("simulate", "fig3", "--steps", "-2"), "steps = -2"),
    (("simulate", "fig3", "--steps", "1.5"), "invalid int value: '1.5'"),
    (("simulate", "fig9"), "invalid choice: 'fig9'"),
    (("simulate", "fig3", "--out", "x.json"), "one .npz file"),
    (("robustness", "--draws", "-1", "--out", "r.csv"),
     "argument --draws: '-1', expected a whole number >= 1"),
    (("robustness", "--draws", "0", "--out", "r.csv"), "argument --draws: '0', expected"),
    (("sweep", "no-such-sweep.toml", "--out", "t.csv"),
     "error: sweep file no-such-sweep.toml: no such file"),
])
def test_cli_errors_are_one_line(capsys, args, match):
    from safecbf.__main__ import main

    try:
        code = main(list(args))
    except SystemExit as e:  # argparse
        code = e.code
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert match in err and "Traceback" not in err


@pytest.mark.slow
def test_cli_ctrl_c_saves_the_partial_run_and_says_interrupted(tmp_path):
    out = tmp_path / "long"
    # Children of a shell started in the background inherit SIGINT ignored; restore the
    # default so that the signal reaches Python whatever launched pytest.
    code = ("import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
            "from safecbf.__main__ import main; sys.exit(main())")
    proc = subprocess.Popen(
        [sys.executable, "-c", code, "simulate", "fig3", "--solver", "clarabel",
         "--progress", "--out", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    watchdog = threading.Timer(180, proc.kill)  # never hang the suite, whatever happens
    watchdog.start()
    try:
        first = proc.stderr.readline()  # the first progress line: steps are being made
        assert first.startswith("fig3 qp2: step "), first
        proc.send_signal(signal.SIGINT)
        stdout, rest = proc.communicate(timeout=120)
    finally:
        watchdog.cancel()
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    lines = [ln for ln in rest.splitlines() if not ln.startswith("fig3 qp2: step ")]
    assert proc.returncode == 130 and "Traceback" not in rest, rest
    (line,) = lines
    assert line.startswith("interrupted; ") and f"saved to {out}.npz" in line
    steps = int(line.split("interrupted; ")[1].split(" of ")[0])
    part = SimulationResult.load(out)
    assert part.w.shape[0] == steps > 0 and part.metadata["complete"] is False
    assert stdout == ""
