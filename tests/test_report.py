"""The report: built from this build's records, never destructive, rendered by a real browser."""

import contextlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import nbformat
import pytest
from markupsafe import escape

from safecbf.pages.execute import RunningKernels, kernel_target
from safecbf.pages.report import MARKER, ROOT, ReportError, build_report, render_index
from safecbf.study import claims
from safecbf.study.claims import CLAIMS, PLANE_CLAIMS

CLAIMS_ALL = {**CLAIMS, **PLANE_CLAIMS}

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")

#: Today's verdicts. A change of verdict fails here, naming the claim and both values; an
#: intended change is a one-line edit of this table.
EXPECTED_VERDICTS = {
    "C1": "reproduced", "C2": "reproduced", "C3": "reproduced", "C4": "reproduced",
    "C5": "reproduced", "C6": "not reproduced", "C7": "reproduced", "C8": "reproduced",
    "C9": "reproduced",
    # the plane's (notebook 09): P1 safe with 52 infeasible agent-steps under full braking;
    # (notebook 10) P3 qp2_sd's pairs kept between feasible samples, no collision
    "P1": "partly", "P2": "reproduced", "P3": "reproduced",
}


@pytest.fixture(scope="module")
def report(built_report):
    return built_report[0]  # the session's build (tests/conftest.py)


def pages(report):
    return sorted(report.parent.glob("*.html"))


def record_copying_notebook(path: Path, records: Path, fail_claim: str | None = None):
    """A notebook that replays a finished build's records (optionally failing one claim)."""
    src = textwrap.dedent(f"""
        import json, os, shutil
        from pathlib import Path
        from safecbf.study import claims
        src, dst = Path({str(records)!r}), Path(os.environ["SAFECBF_RECORD_DIR"])
        for f in src.iterdir():
            shutil.copy(f, dst / f.name)
        fail = {fail_claim!r}
        if fail:
            values = json.loads((src / f"claim-{{fail}}.json").read_text())["values"]
            values["safety"]["position_excess"] = 0.25   # a run that left the box
            print(claims.format_record(claims.record(fail, values)))
        """)
    nbformat.write(nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell(src)]), path)
    return path


def test_verdicts_are_the_expected_ones(report):
    records = report.parent / "records"
    got = {c: json.loads((records / f"claim-{c}.json").read_text())["verdict"]
           for c in CLAIMS_ALL}
    changed = {c: f"expected {EXPECTED_VERDICTS[c]!r}, this build measured {got[c]!r}"
               for c in CLAIMS_ALL if got[c] != EXPECTED_VERDICTS[c]}
    assert not changed, changed


def test_ledger_prints_criterion_measurement_and_verdict_of_each_record(report):
    text = report.read_text()
    records = report.parent / "records"
    for c in CLAIMS_ALL:
        rec = json.loads((records / f"claim-{c}.json").read_text())
        row = re.search(rf'<tr id="{c}">(.*?)</tr>', text, re.S)
        assert row, c
        cells = row.group(1)
        assert re.search(r'class="measured">[^<]*\d', cells), c  # a measured number
        assert "{" not in re.search(r'class="measured">([^<]*)<', cells).group(1), c
        assert escape(CLAIMS_ALL[c].criterion) in cells, c
        assert f'>{rec["verdict"]}</td>' in cells, c


def test_every_bound_comes_within_five_percent_in_a_judged_run(report):
    """Position, velocity and input: each is approached by a run a safety claim is judged on."""
    records = report.parent / "records"
    runs = []
    for c in ("C5", "C7", "C8"):
        values = json.loads((records / f"claim-{c}.json").read_text())["values"]
        runs += [values, *values.get("bound_runs", [])]
    for bound in ("position", "velocity", "input"):
        assert max(r["bound_use"][bound] for r in runs) >= claims.EXERCISED, bound


def test_every_summary_number_comes_from_a_record(report):
    text = report.read_text()
    records = report.parent / "records"
    agreement = json.loads((records / "measurement-solver-agreement.json").read_text())
    assert agreement["values"]["qps"] >= 1000
    summary = text[text.index('id="summary"'):text.index('id="claims"')]
    assert escape(agreement["text"]) in summary
    c3 = json.loads((records / "claim-C3.json").read_text())["values"]
    assert f"t = {c3['first_time']:.2f} s" in summary
    assert "continuous time" in summary
    safety = text[text.index('id="safety"'):text.index('id="solvers"')]
    assert "continuous-time closed loop" in safety
    for f in sorted(records.glob("safety-*.json")):
        rec = json.loads(f.read_text())
        assert f'id="safety-{rec["scenario"]}"' in safety


def test_no_page_shows_an_error_stderr_or_a_machine_path(report):
    for page in pages(report):
        html = page.read_text()
        # error outputs and stderr streams are both rendered with this MIME type
        assert 'data-mime-type="application/vnd.jupyter.stderr"' not in html, page.name
        assert "Traceback" not in html, page.name
        assert "site-packages" not in html and str(ROOT) not in html, page.name
        assert not re.search(r">\s*## ", html), page.name  # a heading rendered as text
        assert "../" + "shared" not in html and "spec" + ".md" not in html, page.name


def test_every_page_can_be_navigated(report):
    names = [p.name for p in pages(report)]
    notebooks = sorted(n for n in names if n[:2].isdigit())
    assert len(notebooks) == 11 and "mathematics.html" in names
    for k, name in enumerate(notebooks):
        html = (report.parent / name).read_text()
        nav = re.search(r'<nav class="report-nav".*?</nav>', html, re.S).group(0)
        assert 'href="index.html"' in nav
        if k > 0:
            assert f'href="{notebooks[k - 1]}" rel="prev"' in nav
        if k + 1 < len(notebooks):
            assert f'href="{notebooks[k + 1]}" rel="next"' in nav
    index = report.read_text()
    assert 'id="contents"' in index and all(f'href="{n}"' in index for n in notebooks)


def test_provenance_marks_fig4_reconstructions(report):
    text = report.read_text()
    table = text[text.index('id="parameters"'):text.index('id="figures"')]
    row = table[table.index("<code>alpha</code>"):table.index("<code>beta</code>")]
    assert "fig4: 0" in row and 'class="reconstructed"' in row and 'class="paper"' in row


def test_links_and_images_are_present(report):
    text = report.read_text()
    build = report.parent
    for href in set(re.findall(r'href="([^"#:]+)(?:#[^"]*)?"', text)):
        assert (build / href).exists(), href
    for stem, anchor in re.findall(r'href="([^"#:]+)\.html#([^"]+)"', text):
        page = (build / f"{stem}.html").read_text()
        assert f'id="{anchor}"' in page, (stem, anchor)
    assert text.count("data:image/png;base64,") >= 7
    assert 'id="figure-qp1-vs-qp2"' in text and 'href="#more-figures"' in text  # beyond the six
    assert (build / "mathjax" / "MathJax.js").exists() and (build / MARKER).exists()


def test_student_answers_are_hidden(report):
    page = (report.parent / "04_qp1_infeasibility.html").read_text()
    assert "sc.replace(rho=" not in page and "Exercise" in page


def test_a_failing_claim_is_shown_and_the_report_still_builds(report, tmp_path):
    """The judging function gets a failing measurement: the ledger says so, the build works."""
    nb = record_copying_notebook(tmp_path / "replay.ipynb", report.parent / "records", "C5")
    index = build_report(tmp_path / "out", notebooks=[nb])
    row = re.search(r'<tr id="C5">(.*?)</tr>', index.read_text(), re.S).group(1)
    assert ">not reproduced</td>" in row and "position 0.25" in row
    # and the index alone renders it from the records too
    html = render_index(index.parent / "records")
    assert ">not reproduced</td>" in re.search(r'<tr id="C5">(.*?)</tr>', html, re.S).group(1)


def test_failing_notebook_keeps_previous_report(report, tmp_path):
    bad = tmp_path / "bad.ipynb"
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell("x = 1"),
                                         nbformat.v4.new_code_cell("assert x == 2, 'x is 1'")])
    nbformat.write(nb, bad)
    out = report.parent
    before = report.read_text()
    with pytest.raises(ReportError, match=r"notebook bad.ipynb failed in cell 2: "
                                          r"AssertionError: x is 1$") as info:
        build_report(out, notebooks=[bad])
    assert info.value.notebook == "bad.ipynb" and info.value.cell == 2
    assert report.read_text() == before
    assert sorted(p.name for p in out.parent.iterdir()) == ["build"]  # nothing left behind


def test_error_output_in_a_notebook_stops_the_build(report, tmp_path):
    """A figure matplotlib cannot typeset does not raise in the cell: it still stops."""
    nb = nbformat.read(ROOT / "notebooks" / "00_overview.ipynb", as_version=4)
    cell = next(i for i, c in enumerate(nb.cells) if "axhspan" in c.source)
    nb.cells[cell].source = nb.cells[cell].source.replace(r"\\leq", r"\\nosuchsymbol")
    broken = tmp_path / "00_broken.ipynb"
    nbformat.write(nb, broken)
    before = report.read_text()
    with pytest.raises(ReportError, match=rf"00_broken.ipynb failed in cell {cell + 1}: "):
        build_report(report.parent, notebooks=[broken])
    assert report.read_text() == before


def test_a_dying_kernel_is_named(tmp_path):
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell("x = 1"),
                                         nbformat.v4.new_code_cell("import os; os._exit(1)")])
    nbformat.write(nb, tmp_path / "dies.ipynb")
    with pytest.raises(ReportError, match=r"notebook dies.ipynb failed in cell 2: the kernel "
                                          r"died"):
        build_report(tmp_path / "out", notebooks=[tmp_path / "dies.ipynb"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dies.ipynb"]


def test_a_foreign_directory_or_a_file_is_refused_untouched(tmp_path):
    thesis = tmp_path / "mine" / "thesis.tex"
    thesis.parent.mkdir()
    thesis.write_text("my work")
    with pytest.raises(ReportError, match=r"holds files that safecbf did not write "
                                          r"\(thesis.tex\); nothing was touched"):
        build_report(thesis.parent, notebooks=[])
    assert thesis.read_text() == "my work" and sorted(thesis.parent.iterdir()) == [thesis]
    with pytest.raises(ReportError, match="is a file, not a directory"):
        build_report(thesis, notebooks=[])
    assert thesis.read_text() == "my work"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine"]


def test_an_unwritable_target_is_one_clear_error():
    with pytest.raises(ReportError, match=r"--out /proc/x: cannot write in /proc"):
        build_report("/proc/x", notebooks=[])


def test_console_output_is_one_line_per_notebook(report, tmp_path, capfd):
    nb = record_copying_notebook(tmp_path / "replay.ipynb", report.parent / "records")
    build_report(tmp_path / "out", notebooks=[nb])
    out, err = capfd.readouterr()
    lines = out.splitlines()
    assert len(lines) == 2 and re.fullmatch(r"\[1/1\] replay +\d+\.\d s", lines[0]), lines
    assert lines[1].startswith("report: ") and err == "", (out, err)


def _build_script(out: Path, notebook: Path, sigint_ignored: bool = False) -> list[str]:
    code = ("import signal\nsignal.signal(signal.SIGINT, signal.SIG_IGN)\n"  # as inherited
            if sigint_ignored else "")
    code += ("import sys\nfrom safecbf.pages.report import build_report\n"
            f"try:\n    build_report({str(out)!r}, notebooks=[{str(notebook)!r}])\n"
            "except KeyboardInterrupt:\n    sys.exit(130)\n")
    return [sys.executable, "-c", code]


def test_two_concurrent_builds_of_one_target(report, tmp_path):
    nb = record_copying_notebook(tmp_path / "replay.ipynb", report.parent / "records")
    out = tmp_path / "reports" / "build"
    procs = [subprocess.Popen(_build_script(out, nb), stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(2)]
    results = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], results
    assert sum("waiting: the report" in err for _, err in results) <= 1
    assert (out / "index.html").exists() and (out / MARKER).exists()
    assert sorted(p.name for p in out.parent.iterdir()) == ["build"]  # no lock, tmp or old


def alive(pid: int) -> bool:
    """Whether process ``pid`` runs (a zombie, dead but not yet reaped, does not)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


def sleeping_notebook(path: Path, started: Path, finished: Path | None = None,
                      seconds: int = 120) -> Path:
    """A notebook that writes its kernel's pid and a child's to ``started``, then sleeps."""
    code = textwrap.dedent(f"""
        import os, pathlib, subprocess, sys, time
        child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep({seconds})"])
        pathlib.Path({str(started)!r}).write_text(f"{{os.getpid()}} {{child.pid}}")
        time.sleep({seconds})
        """)
    cells = [nbformat.v4.new_code_cell(code)]
    if finished is not None:
        cells.append(nbformat.v4.new_code_cell(f"pathlib.Path({str(finished)!r}).touch()"))
    nbformat.write(nbformat.v4.new_notebook(cells=cells), path)
    return path


def test_a_failing_notebook_stops_the_ones_running_beside_it(tmp_path):
    """jobs=2: the failure is reported as soon as it happens; its neighbour's kernel and the
    process it started are killed, and nothing of the build is left."""
    started, finished = tmp_path / "started", tmp_path / "finished"
    slow = sleeping_notebook(tmp_path / "slow.ipynb", started, finished)
    bad = tmp_path / "bad.ipynb"
    nbformat.write(nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell(
        "import pathlib, time\n"
        f"while not pathlib.Path({str(started)!r}).exists(): time.sleep(0.1)\n"
        "raise ValueError('bad notebook')")]), bad)
    with pytest.raises(ReportError, match=r"^notebook bad.ipynb failed in cell 1: ValueError: "
                                          r"bad notebook$"):
        build_report(tmp_path / "out", notebooks=[slow, bad], jobs=2)
    pids = [int(p) for p in started.read_text().split()]
    assert not finished.exists()  # stopped in its first cell, not waited for
    assert not any(alive(pid) for pid in pids), pids
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.ipynb", "slow.ipynb", "started"]


def _writer(path: Path, name: str) -> Path:
    code = ("from safecbf.study.records import write_record\n"
            f"write_record('measurement-shared', {{'by': {name!r}}})\nprint('wrote')")
    nbformat.write(nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell(code)]), path)
    return path


def test_a_record_written_by_two_notebooks_is_an_error(tmp_path):
    """Notebooks run at once: which of two writers of one record wins is not to be left to
    chance, whatever the number of jobs."""
    first, second = _writer(tmp_path / "a.ipynb", "a"), _writer(tmp_path / "b.ipynb", "b")
    for jobs in (1, 2):
        with pytest.raises(ReportError, match=r"notebooks a.ipynb and b.ipynb both wrote the "
                                              r"record measurement-shared.json"):
            build_report(tmp_path / "out", notebooks=[first, second], jobs=jobs)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.ipynb", "b.ipynb"]


def test_pages_do_not_depend_on_the_number_of_jobs(report, tmp_path, capfd):
    """The pages are in the notebooks' order, with the same navigation, for any number of
    jobs. At jobs=3 the first notebook waits for the last one, which starts only when a
    job is free: it ends after the others, yet its page and place are the same."""
    flag = tmp_path / "flag"
    waits = ("import pathlib, time\n"
             f"while not pathlib.Path({str(flag)!r}).exists(): time.sleep(0.05)\n")
    sources = {"first": waits + "print('first')", "second": "print('second')",
               "third": "print('third')",
               "last": f"import pathlib\npathlib.Path({str(flag)!r}).touch()"}
    notebooks = []
    for name, src in sources.items():
        notebooks.append(tmp_path / f"{name}.ipynb")
        nbformat.write(nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell(src)]),
                       notebooks[-1])
    notebooks.insert(3, record_copying_notebook(tmp_path / "replay.ipynb",
                                                report.parent / "records"))
    built = {}
    for jobs in (1, 3):
        flag.unlink(missing_ok=True)
        if jobs == 1:
            flag.touch()  # one at a time: the first cannot wait for the last
        capfd.readouterr()
        index = build_report(tmp_path / f"out{jobs}", notebooks=notebooks, jobs=jobs)
        ended = [line.split()[1] for line in capfd.readouterr().out.splitlines()[:-1]]
        assert sorted(ended) == sorted([*sources, "replay"])
        if jobs == 3:
            assert ended[0] != "first", ended
        built[jobs] = {p.name: p.read_text() for p in index.parent.glob("*.html")
                       if p.name != "index.html"}
        records = sorted(p.name for p in (index.parent / "records").iterdir())
        assert records == sorted(p.name for p in (report.parent / "records").iterdir())
    assert built[1] == built[3] and sorted(built[1]) == [
        "course.html", "first.html", "last.html", "mathematics.html", "replay.html",
        "second.html", "third.html"]


def test_two_notebooks_of_one_name_or_a_broken_file_are_one_line_errors(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    one, other = _writer(tmp_path / "a" / "x.ipynb", "a"), _writer(tmp_path / "b" / "x.ipynb", "b")
    with pytest.raises(ReportError, match=r"^notebooks .*/a/x.ipynb and .*/b/x.ipynb have one "
                                          r"name, 'x', and would make one page; rename one$"):
        build_report(tmp_path / "out", notebooks=[one, other])
    broken = tmp_path / "broken.ipynb"
    broken.write_text("{ not a notebook")
    with pytest.raises(ReportError, match=r"^notebook broken.ipynb failed: \w+: .+$") as info:
        build_report(tmp_path / "out", notebooks=[broken, one], jobs=2)
    assert "\n" not in str(info.value) and info.value.notebook == "broken.ipynb"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b", "broken.ipynb"]


class FakeProvisioner:
    def __init__(self, pid, pgid):
        self.pid, self.pgid = pid, pgid


def _sleeper(**kwargs) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"], **kwargs)


def test_stopped_kernels_are_killed_with_their_group_or_alone():
    """A kernel leading its own session dies with its group, even when registered after
    stop(); a process in this process's group is killed alone; no pid, or this process,
    registers nothing."""
    leader = _sleeper(start_new_session=True)
    code = ("import subprocess, sys, time\n"
            "c = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(120)'])\n"
            "print(c.pid, flush=True); time.sleep(120)")
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True,
                              start_new_session=True)
    child = int(parent.stdout.readline())
    alone = _sleeper()  # in pytest's process group
    try:
        assert kernel_target(FakeProvisioner(leader.pid, leader.pid)) == (leader.pid, True)
        assert kernel_target(FakeProvisioner(alone.pid, os.getpgrp())) == (alone.pid, False)
        assert kernel_target(FakeProvisioner(None, None)) is None
        assert kernel_target(FakeProvisioner(os.getpid(), os.getpgrp())) is None
        kernels = RunningKernels()
        kernels.add(1, kernel_target(FakeProvisioner(alone.pid, os.getpgrp())))
        kernels.add(2, kernel_target(FakeProvisioner(leader.pid, leader.pid)))
        kernels.discard(2)  # ended: not killed
        kernels.stop()
        assert alone.wait(timeout=60) == -signal.SIGKILL
        assert leader.poll() is None
        kernels.add(3, kernel_target(FakeProvisioner(parent.pid, parent.pid)))  # after stop
        assert parent.wait(timeout=60) == -signal.SIGKILL
        deadline = time.monotonic() + 60
        while alive(child) and time.monotonic() < deadline:  # reaped by init, not by us
            time.sleep(0.05)
        assert not alive(child)
    finally:
        for proc in (leader, parent, alone):
            proc.kill()
            proc.wait()


@pytest.mark.parametrize("jobs", [0, -1, 1.5, True, "2"])
def test_jobs_must_be_a_whole_number(tmp_path, jobs):
    with pytest.raises(ReportError, match=rf"^jobs = {re.escape(repr(jobs))}, expected None "
                                          r"\(every core\) or a whole number >= 1$"):
        build_report(tmp_path / "out", notebooks=[], jobs=jobs)
    assert not (tmp_path / "out").exists()


def _signal_once_started(proc: subprocess.Popen, started: Path, sig) -> tuple[str, str]:
    """Send ``sig`` to a build once its sleeping notebook has started; return its output."""
    try:
        deadline = time.monotonic() + 120
        while not started.exists() and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.2)
        assert started.exists(), proc.communicate()
        proc.send_signal(sig)
        return proc.communicate(timeout=60)
    finally:
        proc.kill()


@pytest.mark.parametrize("sigint_ignored", [False, True], ids=["sigint", "sigint-was-ignored"])
def test_ctrl_c_keeps_the_previous_report(report, tmp_path, sigint_ignored):
    """Ctrl-C stops the build, its kernel and what the kernel started, even in a process
    started with SIGINT ignored (a shell's background job), as a kernel in the main thread
    did; the previous report stays."""
    started = tmp_path / "started"
    slow = sleeping_notebook(tmp_path / "slow.ipynb", started)
    out = tmp_path / "build"
    shutil.copytree(report.parent, out)
    before = (out / "index.html").read_text()
    proc = subprocess.Popen(_build_script(out, slow, sigint_ignored), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    stdout, stderr = _signal_once_started(proc, started, signal.SIGINT)
    assert proc.returncode == 130, (stdout, stderr)
    assert stderr.strip().splitlines() == [f"interrupted: the report in {out} was not changed"]
    assert (out / "index.html").read_text() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["build", "slow.ipynb", "started"]
    pids = [int(p) for p in started.read_text().split()]
    assert not any(alive(pid) for pid in pids), pids  # the kernel and what it started


def test_sigterm_answers_143_and_keeps_the_previous_report(report, tmp_path):
    """``python -m safecbf report`` stopped by SIGTERM says "terminated" and exits 143, as
    ``simulate`` and ``sweep`` do; the previous report stays."""
    started = tmp_path / "started"
    notebooks = tmp_path / "notebooks"
    notebooks.mkdir()
    sleeping_notebook(notebooks / "slow.ipynb", started)
    out = tmp_path / "build"
    shutil.copytree(report.parent, out)
    before = (out / "index.html").read_text()
    code = ("import sys\nfrom pathlib import Path\nimport safecbf.pages.report as R\n"
            f"R.NOTEBOOKS = Path({str(notebooks)!r})\n"
            "from safecbf.__main__ import main\n"
            f"sys.exit(main(['report', '--out', {str(out)!r}]))\n")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    stdout, stderr = _signal_once_started(proc, started, signal.SIGTERM)
    assert proc.returncode == 143, (stdout, stderr)
    assert stderr.strip().splitlines()[-1] == f"terminated: the report in {out} was not changed"
    assert (out / "index.html").read_text() == before


def test_a_report_directory_holding_a_users_file_is_refused(tmp_path, capsys):
    """The marker lists what the build wrote; anything else in the directory refuses the
    build, named, and nothing is touched (the user's file used to be deleted)."""
    from safecbf.__main__ import main
    from safecbf.pages.report import _check_target, _write_marker

    out = tmp_path / "build"
    (out / "mathjax" / "fonts").mkdir(parents=True)
    (out / "index.html").write_text("report")
    (out / "mathjax" / "fonts" / "a.woff").write_text("")
    _write_marker(out)
    _check_target(out)  # only what the build wrote: it may be replaced
    for foreign in ("my-notes.txt", "mathjax/fonts/mine.css", "drafts"):
        path = out / foreign
        path.mkdir() if foreign == "drafts" else path.write_text("mine")
        with pytest.raises(ReportError, match=rf"holds files that safecbf did not write "
                                              rf"\({re.escape(foreign)}\); nothing was touched"):
            _check_target(out)
        assert main(["report", "--out", str(out)]) == 2  # refused before any notebook runs
        assert foreign in capsys.readouterr().err
        assert path.exists() and (out / "index.html").read_text() == "report"
        path.rmdir() if foreign == "drafts" else path.unlink()
    _check_target(out)


@pytest.mark.browser
@pytest.mark.skipif(CHROMIUM is None, reason="Debian's chromium is not installed")
def test_report_renders_in_headless_chromium(report):
    """Every page, as a reader's browser shows it: MathJax typesets without an error, every
    image loads, and nothing is fetched that the report does not hold (a missing font file
    included: CI's run caught one that only the plane's pages asked for)."""
    from playwright.sync_api import sync_playwright

    pages = sorted(report.parent.glob("*.html"))
    assert len(pages) >= 13, pages
    errors, failed = [], []
    with sync_playwright() as pw:
        browser = pw.chromium.launch(
            executable_path=CHROMIUM,
            args=["--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--no-first-run"])
        page = browser.new_page()
        current = [""]
        page.on("console", lambda m: errors.append((current[0], m.text))
                if m.type == "error" else None)
        page.on("pageerror", lambda e: errors.append((current[0], str(e))))
        page.on("requestfailed", lambda r: failed.append((current[0], r.url)))
        for path in pages:
            name = current[0] = path.name
            notebook = name[:2].isdigit()
            page.goto(path.as_uri())
            page.wait_for_function(
                "() => window.MathJax && MathJax.Hub && MathJax.Hub.queue.pending === 0",
                timeout=60_000)
            n_math = page.evaluate("document.querySelectorAll('.MathJax_MathML math').length")
            images = page.evaluate(
                "Array.from(document.images).map(i => [i.complete, i.naturalWidth])")
            if notebook or name in ("index.html", "mathematics.html"):
                assert n_math > 0, name
            assert all(ok and w > 0 for ok, w in images), (name, images)
            if notebook:
                assert images, name
            assert "Math Processing Error" not in page.content(), name
        browser.close()
    assert not errors, (errors, failed)
    assert not failed, failed  # nothing fetched from the network or missing


def test_beyond_the_paper_shows_both_studies_from_their_records(report):
    html = report.read_text()
    records = report.parent / "records"
    for key in ("sampled-data", "robustness"):
        rec = json.loads((records / f"study-{key}.json").read_text())
        section = re.search(rf'<h3 id="study-{key}">(.*?)(?=<h3 )', html, re.S).group(1)
        assert rec["text"] and rec["figures"] and rec["tables"], key
        for para in rec["text"]:
            assert str(escape(para)) in section, (key, para[:60])
        for name in rec["figures"]:
            assert f'<figure id="figure-{name}">' in section, (key, name)
        assert section.count("<table") == len(rec["tables"])


def test_a_missing_study_stops_the_index(report, tmp_path):
    records = tmp_path / "records"
    shutil.copytree(report.parent / "records", records)
    (records / "study-robustness.json").unlink()
    with pytest.raises(ReportError, match=r"no notebook recorded the study \['robustness'\]"):
        render_index(records)


def _stale(*folders: Path) -> list[str]:
    """The temporary directories of builds in ``folders``: a report's, a kernel log's."""
    return sorted(p.name for folder in folders for p in folder.iterdir()
                  if re.search(r"\.(tmp|old)-|^safecbf-kernel-", p.name))


@pytest.mark.slow
def test_sigterm_answers_143_and_leaves_nothing_behind(tmp_path):
    """``python -m safecbf report`` stopped by SIGTERM exits 143 and says "terminated" (it
    answered 130 and "interrupted"), with no temporary directory, kernel log or kernel left
    (no earlier report needed: a new target stays absent)."""
    started, scratch = tmp_path / "started", tmp_path / "tmp"
    notebooks = tmp_path / "notebooks"
    notebooks.mkdir()
    scratch.mkdir()
    sleeping_notebook(notebooks / "slow.ipynb", started)
    out = tmp_path / "reports" / "build"
    code = ("import sys\nfrom pathlib import Path\nimport safecbf.pages.report as R\n"
            f"R.NOTEBOOKS = Path({str(notebooks)!r})\n"
            "from safecbf.__main__ import main\n"
            f"sys.exit(main(['report', '--out', {str(out)!r}]))\n")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, TMPDIR=str(scratch)))
    stdout, stderr = _signal_once_started(proc, started, signal.SIGTERM)
    assert proc.returncode == 143, (stdout, stderr)
    assert stderr.strip().splitlines()[-1] == f"terminated: the report in {out} was not changed"
    assert list(out.parent.iterdir()) == [] and _stale(scratch) == []
    pids = [int(p) for p in started.read_text().split()]
    assert not any(alive(pid) for pid in pids), pids


@pytest.mark.slow
def test_a_build_killed_outright_is_cleaned_up_by_the_next(tmp_path):
    """SIGKILL mid-build left ``DIR.tmp-*`` and ``/tmp/safecbf-kernel-*`` forever; they carry
    the dead build's process number now, and the next build removes them (whether it
    succeeds or not), with its own. A directory of another name, or of a process still
    running, is left alone."""
    started, scratch = tmp_path / "started", tmp_path / "tmp"
    scratch.mkdir()
    slow = sleeping_notebook(tmp_path / "slow.ipynb", started)
    out = tmp_path / "reports" / "build"
    env = dict(os.environ, TMPDIR=str(scratch))
    proc = subprocess.Popen(_build_script(out, slow), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)
    try:
        _signal_once_started(proc, started, signal.SIGKILL)
    finally:
        for pid in (int(p) for p in started.read_text().split()) if started.exists() else ():
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)  # the orphaned kernel and its child
    assert proc.returncode == -signal.SIGKILL
    left = _stale(out.parent, scratch)
    assert [re.sub(r"-\w+$", "", name) for name in left] == [
        f"build.tmp-{proc.pid}", f"safecbf-kernel-{proc.pid}"], left
    kept = [out.parent / "build.tmp-notes", out.parent / f"build.tmp-{os.getpid()}-in-use"]
    for path in kept:
        path.mkdir()
    bad = tmp_path / "bad.ipynb"
    nbformat.write(nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell(
        "raise ValueError('bad notebook')")]), bad)
    rebuild = subprocess.run(_build_script(out, bad), capture_output=True, text=True, env=env,
                             timeout=600)
    assert rebuild.returncode != 0 and "bad notebook" in rebuild.stderr, rebuild.stderr
    assert _stale(scratch) == []
    assert sorted(p.name for p in out.parent.iterdir()) == sorted(p.name for p in kept)


# --------------------------------------------------------------------------- the plane
def _plane_run(controller="qp2", **change):
    """A plane run's record as notebook 09 writes it (claims.plane_run of its summary)."""
    run = {"scenario": "obstacle-field-16", "controller": controller, "on_infeasible": "brake",
           "n_agents": 16, "dt": 0.01, "steps": 4666, "complete": True, "D_s": 0.2,
           "collisions": 0, "obstacle_hits": 0, "min_pair_distance": 0.2115,
           "min_obstacle_clearance": 0.2064,
           "bound_excess": dict.fromkeys(claims.PLANE_BOUNDS, 0.0),
           "infeasible_agent_steps": 52, "agents_ever_infeasible": 4,
           "final_formation_error_max": 2.26, "n_obstacles": 8}
    return {**run, **change}


def records_without_notebooks(records: Path, monkeypatch, p1=None) -> Path:
    """A build's records, written here without running a notebook: the paper's claims, the
    safety table, the solvers' agreement, the six figures and the two studies as stand-ins;
    the plane's claims by :func:`claims.record`, judged by their criteria."""
    records.mkdir()
    for c in CLAIMS:
        (records / f"claim-{c}.json").write_text(json.dumps(
            {"claim": c, "statement": f"statement {c}", "measures": "m",
             "criterion": CLAIMS[c].criterion, "measured": f"measured {c}: 1",
             "verdict": "reproduced", "values": {"count": 3, "first_time": 11.6},
             "notebook": CLAIMS[c].notebook, "section": CLAIMS[c].section}))
    (records / "safety-fig3.json").write_text(json.dumps(
        {"scenario": "fig3", "controller": "qp2", "steps": 10, "dt": 1e-3, "min_h_plus": 0.1,
         "min_h_minus": 0.1, "min_h_s": 1.0, "position_excess": 0.0,
         "position_excess_between_samples": 0.0, "velocity_excess": 0.0, "input_excess": 0.0,
         "infeasible_steps": 0}))
    (records / "measurement-solver-agreement.json").write_text(json.dumps(
        {"key": "solver-agreement", "text": "The solvers agree.", "values": {}}))
    for name in ("fig1", "fig2", "fig3", "fig4", "fig5", "fig6"):
        (records / f"figure-{name}.png").write_bytes(b"png")
    for key in ("sampled-data", "robustness"):
        (records / f"study-{key}.json").write_text(json.dumps(
            {"key": key, "title": key, "notebook": "07_sampled_data", "text": ["t"],
             "tables": [], "figures": [], "values": {}}))
    monkeypatch.setenv("SAFECBF_RECORD_DIR", str(records))
    qp2 = _plane_run(**({"infeasible_without_orthant": 52} | (p1 or {})))
    claims.record("P1", qp2)
    claims.record("P2", {"qp1": _plane_run("qp1", infeasible_agent_steps=942,
                                           agents_ever_infeasible=14), "qp2": qp2})
    claims.record("P3", _plane_run("qp2_sd", scenario="swap-16", n_agents=16, steps=2000,
                                   n_obstacles=0, min_obstacle_clearance=float("inf"),
                                   pair_periods_checked=31_000, pair_periods_kept=31_000,
                                   smallest_end_barrier=1.3e-5))
    monkeypatch.delenv("SAFECBF_RECORD_DIR")
    return records


def test_the_plane_has_its_own_ledger_after_the_papers(tmp_path, monkeypatch):
    records = records_without_notebooks(tmp_path / "records", monkeypatch)
    html = render_index(records, pages={"09_plane": "09_plane.html",
                                        "10_collisions": "10_collisions.html"})
    paper = html[html.index('id="claims"'):html.index('id="plane"')]
    section = html[html.index('<h2 id="plane">'):html.index('id="safety"')]
    assert 'href="#plane"' in html
    assert re.findall(r'<tr id="(\w+)">', paper) == list(CLAIMS)
    assert re.findall(r'<tr id="(\w+)">', section) == list(PLANE_CLAIMS)
    for key, verdict in (("P1", "partly"), ("P2", "reproduced"), ("P3", "reproduced")):
        rec = json.loads((records / f"claim-{key}.json").read_text())
        assert rec["verdict"] == verdict
        row = re.search(rf'<tr id="{key}">(.*?)</tr>', section, re.S).group(1)
        assert str(escape(rec["criterion"])) in row and str(escape(rec["measured"])) in row
        assert f'>{verdict}</td>' in row and str(escape(rec["statement"])) in row
        page = CLAIMS_ALL[key].notebook
        assert f'href="{page}.html#{CLAIMS_ALL[key].section}"' in row
    assert "Of our 3 claims in the plane: 2 reproduced (P2, P3); 1 partly (P1)." in section
    assert ('Measured and drawn in <a href="09_plane.html">09_plane</a>, '
            '<a href="10_collisions.html">10_collisions</a>.') in section


def test_a_plane_claim_not_reproduced_is_shown(tmp_path, monkeypatch):
    records = records_without_notebooks(tmp_path / "records", monkeypatch,
                                        p1={"collisions": 2, "min_pair_distance": 0.17})
    html = render_index(records)
    row = re.search(r'<tr id="P1">(.*?)</tr>', html, re.S).group(1)
    assert ">not reproduced</td>" in row and "closest pair 0.1700 m" in row
    assert "2 pair-periods" in row and "0 claims" not in html
    assert "1 not reproduced (P1)" in html


@pytest.mark.parametrize("key", ["P1", "P2", "P3"])
def test_a_missing_plane_claim_stops_the_index(tmp_path, monkeypatch, key):
    records = records_without_notebooks(tmp_path / "records", monkeypatch)
    render_index(records)  # complete: renders
    (records / f"claim-{key}.json").unlink()
    with pytest.raises(ReportError, match=rf"no notebook recorded the plane's claim\(s\) "
                                          rf"\['{key}'\] of the section In the plane"):
        render_index(records)
