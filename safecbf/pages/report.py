"""The reproduction report: execute every notebook, convert it, compose the index from records.

``make report`` (``python -m safecbf report``) runs each notebook in a fresh kernel through
:func:`safecbf.pages.execute.run_notebook` (so a cell that raises, an error output or any stderr
text stops the build, naming the notebook and the cell; one notebook per core at a time),
converts it to HTML, and composes the index from the records the notebooks wrote during this
build: claims and their verdicts, safety margins, the solvers' agreement, figures and
findings. The pages come from the Jinja2 templates and the stylesheet in ``reports/``; this
module only gathers and renders.

Nothing of the user's is lost:

* the build goes into a temporary directory beside the target and replaces it only when
  everything succeeded, so a failure or Ctrl-C leaves the previous report as it was;
* a target that holds anything safecbf did not write (no :data:`MARKER` file) is refused,
  never emptied; a target that is a file is refused too;
* a lock file serialises concurrent builds of one target (the second waits), and every path
  out of a build, success, failure or interruption, removes its temporary directories.
"""

from __future__ import annotations

import base64
import contextlib
import datetime as dt
import fcntl
import json
import operator
import os
import platform
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from ..errors import SafeCBFError, Terminated
from ..files import private_directory, swap_directory
from ..model.scenarios import CAPTIONS, FIG4_REASONS, FIGURES, PAPER_CONTROLLER, REASONS, paper
from ..run.compiled import check_cache
from ..run.result_file import versions
from ..study.claims import CLAIMS, PLANE_CLAIMS, VERDICTS
from . import site
from .course import for_edition
from .execute import NotebookError, RunningKernels, run_notebook

__all__ = ["EDITIONS", "MARKER", "ReportError", "build_report", "render_index",
           "render_pages"]

ROOT = Path(__file__).resolve().parents[2]  # the repository: safecbf/pages/ is two below
NOTEBOOKS = ROOT / "notebooks"
REPORTS = ROOT / "reports"
TEMPLATES = REPORTS / "templates"
#: The file that marks a directory as a report safecbf wrote (and may therefore replace).
MARKER = ".safecbf-report"
#: ``student``: exercise answers removed; ``teacher``: answers shown.
EDITIONS = ("student", "teacher")
#: MathJax 2 from jupyter-server-mathjax. Its HTML-CSS output needs web fonts, which a
#: browser refuses to load from file:// pages; the local config written by
#: :func:`_copy_mathjax` selects the native MathML output instead (no fonts, no network).
MATHJAX_CONFIG = "TeX-AMS-MML_HTMLorMML-full,Safe,safecbf"
MATHJAX_LOCAL_CONFIG = """MathJax.Hub.Config({menuSettings: {renderer: "NativeMML"},
  "HTML-CSS": {availableFonts: ["STIX-Web"], preferredFont: "STIX-Web", webFont: "STIX-Web",
               imageFont: null}});
MathJax.Ajax.loadComplete("[MathJax]/config/safecbf.js");
"""
#: Where a claim is not reproduced, what we think the reason is (no numbers: those are in
#: the claim's record and the findings).
WHY_NOT = {
    "C5": "The safety part of the claim is judged separately from the tracking part in the "
          "criterion; tracking depends on the reconstructed leader, graph and gains.",
    "C6": "The finding on sampling above says what a finer sampling changes; the paper's "
          "sampling period and solver details are on the missing page.",
}


#: The studies beyond the paper the index shows, in order (``record_study`` keys).
STUDIES = ("sampled-data", "robustness")

class ReportError(SafeCBFError):
    """The report could not be built; the previous report, if any, is untouched.

    Parameters
    ----------
    message : str
        One line: what went wrong (the notebook and its cell, counted from 1, when a
        notebook failed) and what to do.
    notebook : str, optional
        The failing notebook's file name.
    cell : int, optional
        The failing cell, counted from 1.
    """

    def __init__(self, message: str, notebook: str | None = None, cell: int | None = None):
        super().__init__(message)
        self.notebook, self.cell = notebook, cell


# --------------------------------------------------------------------------- the target
def _check_target(out: Path, marker: str = MARKER, what: str = "report",
                  error: type[SafeCBFError] = None) -> None:
    """Refuse a target that is a file, or a directory holding files we did not write.

    ``marker`` names the file that says safecbf wrote the directory (a report's, a
    course's); ``what`` names the thing for the message; ``error`` is the class raised.
    """
    error = error or ReportError
    if out.exists() and not out.is_dir():
        raise error(f"--out {out} is a file, not a directory; the {what} is a directory: "
                    f"choose a new directory, an empty one or an earlier {what}")
    if not out.is_dir():
        return
    if not (out / marker).exists():
        foreign = sorted(p.name for p in out.iterdir())
    else:
        listed = _listed(out / marker)
        foreign = [] if listed is None else sorted(
            str(p.relative_to(out)) for p in out.rglob("*")
            if str(p.relative_to(out)) not in listed and p.name != marker)
    if foreign:
        shown = ", ".join(foreign[:3]) + (", ..." if len(foreign) > 3 else "")
        raise error(
            f"--out {out} holds files that safecbf did not write ({shown}); nothing was "
            f"touched. Move them out, or choose a new or empty directory, or one holding only "
            f"an earlier {what}")


def _listed(marker: Path) -> set | None:
    """Return the entries a report's marker lists (None: a marker from before it listed any)."""
    try:
        data = json.loads(marker.read_text())
    except (OSError, ValueError):
        return None
    files = data.get("files") if isinstance(data, dict) else None
    return set(files) if isinstance(files, list) else None


def _write_marker(directory: Path) -> None:
    """Write the report's marker, listing every entry of ``directory`` (it is the build's)."""
    entries = sorted(str(p.relative_to(directory)) for p in directory.rglob("*"))
    (directory / MARKER).write_text(json.dumps(
        {"written_by": "safecbf: `python -m safecbf report` may replace this directory while "
                       "it holds only what is listed here", "files": entries}, indent=1) + "\n")


@contextlib.contextmanager
def _locked(out: Path):
    """Hold an exclusive lock on ``out`` for the whole build; wait if another build holds it.

    The lock file sits beside the target and is removed when released; after acquiring, the
    file is checked to be the one at the path (a releasing build may have just removed it).
    """
    path = out.parent / f".{out.name}.lock"
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "another process"
            print(f"waiting: the report in {out} is being built by process {holder}",
                  file=sys.stderr, flush=True)
            fcntl.flock(fd, fcntl.LOCK_EX)
        try:
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)  # the file was removed by the build we waited for: lock the new one
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        yield
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(path)
        os.close(fd)


# --------------------------------------------------------------------------- pages
def _jinja():
    import jinja2

    return jinja2.Environment(loader=jinja2.FileSystemLoader(TEMPLATES),
                              autoescape=jinja2.select_autoescape(["html", "j2"]),
                              undefined=jinja2.StrictUndefined, keep_trailing_newline=True)


#: The course page and the mathematics page: the first and last stops of the navigation,
#: around the notebooks.
COURSE_PAGE = {"href": "course.html", "title": "course"}
MATHEMATICS_PAGE = {"href": "mathematics.html", "title": "mathematics"}


def _sequence(page_list: list[dict]) -> list[dict]:
    """Return the pages in reading order: the course page, the notebooks, the mathematics."""
    return [COURSE_PAGE, *page_list, MATHEMATICS_PAGE]


def _nav(env, pages: list[dict], index: int | None, bottom: bool = False) -> str:
    prev = pages[index - 1] if index is not None and index > 0 else None
    nxt = pages[index + 1] if index is not None and index + 1 < len(pages) else None
    return env.get_template("nav.html.j2").render(prev=prev, next=nxt, bottom=bottom)


def _notebook_html(nb, title: str, nav: str, edition: str, bottom: str = "") -> str:
    """One notebook's page: ``nav`` at the top, ``bottom`` at the end, links to the pages."""
    from nbconvert import HTMLExporter

    nb = for_edition(_without_widgets(nb), edition)  # answers, tests, report cells: teacher's
    exporter = HTMLExporter(template_name="lab")
    exporter.mathjax_url = f"mathjax/MathJax.js?config={MATHJAX_CONFIG}"
    body, _ = exporter.from_notebook_node(nb, resources={"metadata": {"name": title}})
    # require.js is fetched from a CDN by the lab template and only serves widgets, which
    # the static pages do not run; the report must open offline.
    body = body.replace(f'<script src="{exporter.require_js_url}"></script>', "")
    body = body.replace("</head>", '<link rel="stylesheet" href="style.css">\n</head>', 1)
    body = re.sub(r"(<body[^>]*>)", lambda m: m.group(1) + nav, body, count=1)
    if bottom:
        body = body.replace("</body>", bottom + "\n</body>", 1)
    return site.rewrite_links(body)


#: The MIME type of a live ipywidgets view: it needs a running kernel (and, in a static page,
#: a widget manager fetched from a CDN), so the static report drops it; every notebook shows
#: the figure of one call of the slider's callback above it instead.
WIDGET_VIEW = "application/vnd.jupyter.widget-view+json"


def _without_widgets(nb):
    """Return a copy of ``nb`` without widget views and without the saved widget state."""
    import copy

    nb = copy.deepcopy(nb)
    nb.metadata.pop("widgets", None)
    for cell in nb.cells:
        if cell.cell_type == "code":
            cell.outputs = [o for o in cell.get("outputs", [])
                            if WIDGET_VIEW not in o.get("data", {})]
    return nb


def _mathematics_html(env, nav_pages: list[dict]) -> str:
    """Render the mathematics page; ``nav_pages`` is the reading order (:func:`_sequence`).

    Its headings carry the ids JupyterLab gives them (the heading's text, spaces as ``-``),
    so a notebook's ``../reports/mathematics.md#anchor`` finds the same heading in both.
    """
    text = (REPORTS / "mathematics.md").read_text(encoding="utf-8")
    k = nav_pages.index(MATHEMATICS_PAGE)
    return env.get_template("page.html.j2").render(
        title="safecbf: the mathematics", mathjax_config=MATHJAX_CONFIG,
        content=_markup(site.markdown_html(text)),
        prev=nav_pages[k - 1] if k > 0 else None,
        next=nav_pages[k + 1] if k + 1 < len(nav_pages) else None)


def _course_html(env, notebooks: list[Path], pages: dict, nav_pages: list[dict],
                 edition: str) -> str:
    """Render the course's landing page: every unit as its notebook describes itself."""
    units = []
    for u in site.units(notebooks):
        units.append({"stem": u.stem, "title": u.title, "href": pages[u.stem],
                      "minutes": u.minutes, "questions": u.questions, "points": u.points,
                      "objectives": [_markup(site.inline_html(o)) for o in u.objectives],
                      "prerequisites": _markup(site.inline_html(u.prerequisites))
                      if u.prerequisites else ""})
    minutes = [u["minutes"] for u in units]
    total = sum(minutes) if minutes and None not in minutes else None  # all stated, or none
    k = nav_pages.index(COURSE_PAGE)
    return env.get_template("course.html.j2").render(
        title="safecbf: the course", mathjax_config=MATHJAX_CONFIG, edition=edition,
        units=units, total_minutes=total,
        prev=nav_pages[k - 1] if k > 0 else None,
        next=nav_pages[k + 1] if k + 1 < len(nav_pages) else None)


def _markup(html: str):
    from markupsafe import Markup

    return Markup(html)  # our own page, converted from our own markdown: no escaping


def _copy_mathjax(target: Path) -> None:
    import jupyter_server_mathjax

    src = Path(jupyter_server_mathjax.__file__).parent / "static"
    shutil.copytree(src, target / "mathjax")
    (target / "mathjax" / "config" / "safecbf.js").write_text(MATHJAX_LOCAL_CONFIG)


def _git_commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT,
                             capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain"], cwd=ROOT, capture_output=True,
                               text=True, check=True).stdout.strip()
        return out + (" (with uncommitted changes)" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


# --------------------------------------------------------------------------- the index
def _read(record_dir: Path, pattern: str) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(record_dir.glob(pattern))]


def _fmt(v) -> str:
    import numpy as np

    if isinstance(v, np.ndarray):
        v = np.round(v, 3)
        return f"{v[0]:g}" if np.all(v == v[0]) else "[" + ", ".join(f"{x:g}" for x in v) + "]"
    if isinstance(v, tuple):
        return "[" + ", ".join(f"{x:g}" for x in v) + "]"
    return str(v)


#: The parameter table's rows: name (a key of the scenarios' provenance) -> value getter.
PARAMETERS = [
    ("N", lambda s: s.n_agents), ("m_hat (g = 1/m_hat)", lambda s: 1 / s.g),
    ("alpha", lambda s: s.alpha), ("beta", lambda s: s.beta), ("f_hat", lambda s: s.f_hat),
    ("p", lambda s: s.p), ("q", lambda s: s.q), ("v", lambda s: s.v),
    ("true_mass", lambda s: s.true_mass), ("k1", lambda s: s.k1), ("k2", lambda s: s.k2),
    ("eps", lambda s: s.eps), ("lam", lambda s: s.lam), ("rho", lambda s: s.rho),
    ("slack_weight", lambda s: s.slack_weight),
    ("adjacency", lambda s: "ring 1-2-3-4-5-1, unit weights"),
    ("leader_weights", lambda s: s.leader_weights), ("leader", lambda s: s.leader),
    ("leader_velocity_known", lambda s: s.leader_velocity_known),
    ("x1_0", lambda s: s.x1_0), ("x2_0", lambda s: s.x2_0), ("T", lambda s: s.T),
    ("dt", lambda s: s.dt),
    ("infeasibility policy", lambda s: "midpoint of the empty interval, saturated"),
]


def _parameters() -> list[dict]:
    """Each parameter's value and provenance, grouped by the figures that share them."""
    scs = {name: paper(name) for name in FIGURES}
    rows = []
    for name, get in PARAMETERS:
        groups: list[dict] = []
        for fig, sc in scs.items():
            prov = sc.provenance[name]
            reason = (FIG4_REASONS.get(name) if fig == "fig4" and name in FIG4_REASONS
                      else REASONS.get(name, ""))
            key = (_fmt(get(sc)), prov, reason)
            for g in groups:
                if g["key"] == key:
                    g["figs"].append(fig)
                    break
            else:
                groups.append({"key": key, "figs": [fig]})
        rows.append({"name": name, "groups": [
            {"figures": "" if len(groups) == 1 else ", ".join(g["figs"]), "value": g["key"][0],
             "provenance": g["key"][1], "reason": g["key"][2]} for g in groups]})
    return rows


def _claim_list(keys: list[str]) -> str:
    return ", ".join(keys)


def _verdict_counts(claims: dict, keys) -> str:
    """Say how many of ``keys`` had each verdict, naming them: "1 reproduced (P2); ..."."""
    by_verdict = {v: [c for c in keys if claims[c]["verdict"] == v] for v in VERDICTS}
    return "; ".join(f"{len(ks)} {verdict} ({_claim_list(ks)})"
                     for verdict, ks in by_verdict.items() if ks)


def _summary(claims: dict, safety: list[dict], agreement: dict) -> list[str]:
    """Compose the summary's sentences, each from a record of this build."""
    counts = _verdict_counts(claims, CLAIMS)
    out = [f"We rebuilt both controllers and two solvers for them. {agreement['text']}",
           f"Of the paper's {len(CLAIMS)} claims: {counts}. The ledger gives each measurement "
           "and the criterion that judged it."]
    c3 = claims["C3"]["values"]
    if c3["count"] > 0:
        out.append(f"QP1 first became infeasible at t = {c3['first_time']:.2f} s on Fig. 2's "
                   f"scenario ({c3['count']} infeasible agent-steps in all).")
    else:
        out.append("QP1 never became infeasible on Fig. 2's scenario in this build.")
    qp2 = [s for s in safety if s["controller"] == "qp2"]
    unsafe = [s["scenario"] for s in qp2 if s["infeasible_steps"] or any(
        s[k] > 0 for k in ("position_excess", "position_excess_between_samples",
                           "velocity_excess", "input_excess"))]
    names = ", ".join(s["scenario"] for s in qp2)
    if not unsafe:
        out.append(f"In the {len(qp2)} QP2 runs ({names}) no bound was exceeded and no QP was "
                   "infeasible, measured on the sampled-data simulation at every sample and "
                   "between samples; the paper's guarantee itself is for continuous time (see "
                   "the safety table).")
    else:
        out.append(f"Of the {len(qp2)} QP2 runs ({names}), {', '.join(unsafe)} exceeded a "
                   "bound or had an infeasible step in the sampled-data simulation (see the "
                   "safety table).")
    return out


def render_index(record_dir, timings: dict | None = None, pages: dict | None = None,
                 wall: float = 0.0, edition: str = "student") -> str:
    """Compose the index page from the records a build's notebooks wrote.

    Parameters
    ----------
    record_dir : str or Path
        The records (``claim-*.json``, ``safety-*.json``, ``measurement-*.json``,
        ``figure-*``, ``finding-*.json``).
    timings : dict, optional
        Notebook stem -> seconds it took.
    pages : dict, optional
        Notebook stem -> its page's file name (a claim links to its notebook when present).
    wall : float
        Seconds the build took.
    edition : {"student", "teacher"}
        Which edition the index belongs to.

    Returns
    -------
    str
        The HTML page.

    Raises
    ------
    ReportError
        If a claim (the paper's or the plane's), a figure, the safety records, the solvers'
        agreement or a study of :data:`STUDIES` were not recorded.
    """
    record_dir = Path(record_dir)
    timings, pages = dict(timings or {}), dict(pages or {})
    claims = {r["claim"]: r for r in _read(record_dir, "claim-*.json")}
    missing = [c for c in CLAIMS if c not in claims]
    if missing:
        raise ReportError(f"no notebook recorded claim(s) {missing}")
    missing = [c for c in PLANE_CLAIMS if c not in claims]
    if missing:
        raise ReportError(f"no notebook recorded the plane's claim(s) {missing} of the "
                          "section In the plane")
    safety = sorted(_read(record_dir, "safety-*.json"), key=lambda s: s["scenario"])
    if not safety:
        raise ReportError("no notebook recorded a run's safety margins")
    measurements = {r["key"]: r for r in _read(record_dir, "measurement-*.json")}
    if "solver-agreement" not in measurements:
        raise ReportError("no notebook recorded the solvers' agreement")
    figures = []
    for name in FIGURES:
        png = record_dir / f"figure-{name}.png"
        if not png.exists():
            raise ReportError(f"no notebook recorded figure {name}")
        figures.append({"name": name, "controller": PAPER_CONTROLLER[name].upper(),
                        "caption": CAPTIONS[name],
                        "png": base64.b64encode(png.read_bytes()).decode()})

    studies = {r["key"]: r for r in _read(record_dir, "study-*.json")}
    missing = [k for k in STUDIES if k not in studies]
    if missing:
        raise ReportError(f"no notebook recorded the stud{'y' if len(missing) == 1 else 'ies'} "
                          f"{missing} of the section Beyond the paper")
    shown = set()  # figures a study shows
    beyond = []
    for key in STUDIES:
        rec = dict(studies[key])
        figs = []
        for name in rec.get("figures", []):
            png = record_dir / f"figure-{name}.png"
            if not png.exists():
                raise ReportError(f"study {key!r} shows figure {name!r}, which no notebook "
                                  "recorded")
            meta = record_dir / f"figure-{name}.json"
            caption = json.loads(meta.read_text())["caption"] if meta.exists() else ""
            figs.append({"name": name, "caption": caption,
                         "png": base64.b64encode(png.read_bytes()).decode()})
            shown.add(name)
        rec["figure_list"] = figs
        beyond.append(rec)

    extra = []  # figures the notebooks recorded beyond the paper's six
    for rec in _read(record_dir, "figure-*.json"):
        png = record_dir / f"figure-{rec['name']}.png"
        if rec["name"] not in FIGURES and rec["name"] not in shown and png.exists():
            extra.append({"name": rec["name"], "caption": rec["caption"],
                          "png": base64.b64encode(png.read_bytes()).decode()})

    def href(notebook, section=None):
        page = pages.get(notebook)
        return None if page is None else page + (f"#{section}" if section else "")

    ledger = [dict(claims[c], href=href(claims[c]["notebook"], claims[c]["section"]))
              for c in CLAIMS]
    plane = [dict(claims[c], href=href(claims[c]["notebook"], claims[c]["section"]))
             for c in PLANE_CLAIMS]
    plane_pages = [{"notebook": n, "href": href(n)}
                   for n in dict.fromkeys(claims[c]["notebook"] for c in PLANE_CLAIMS)]
    findings = [dict(f, href=href(f["notebook"])) for f in _read(record_dir, "finding-*.json")]
    for rec in beyond:
        rec["href"] = href(rec["notebook"])
    explanations = [dict(claims[c], why=WHY_NOT.get(c, "")) for c in CLAIMS
                    if claims[c]["verdict"] != "reproduced"]
    environment = [(k, str(v)) for k, v in versions().items()]
    environment += [("machine", f"{_cpu_name()}, {platform.machine()}, {os.cpu_count()} cores"),
                    ("date", f"{dt.datetime.now(dt.timezone.utc):%Y-%m-%d %H:%M UTC}"),
                    ("git commit", _git_commit())]
    environment += [(f"notebook {k}", f"{v:.1f} s") for k, v in timings.items()]
    environment.append(("report build", f"{wall:.1f} s"))
    env = _jinja()
    page_list = [{"href": p, "title": k} for k, p in pages.items()]
    return env.get_template("index.html.j2").render(
        title="safecbf: reproduction report", mathjax_config=MATHJAX_CONFIG, prev=None,
        next=COURSE_PAGE, edition=edition,
        built=f"{dt.datetime.now(dt.timezone.utc):%Y-%m-%d %H:%M UTC}", commit=_git_commit(),
        pages=page_list, summary=_summary(claims, safety, measurements["solver-agreement"]),
        claims=ledger, plane=plane, plane_pages=plane_pages,
        plane_counts=f"Of our {len(PLANE_CLAIMS)} claims in the plane: "
                     f"{_verdict_counts(claims, PLANE_CLAIMS)}.",
        safety=safety, agreement=measurements["solver-agreement"]["text"],
        parameters=_parameters(), figures=figures, extra_figures=extra, findings=findings,
        studies=beyond,
        explanations=explanations, environment=environment)


# --------------------------------------------------------------------------- the build
def _progress(line: str) -> None:
    print(line, flush=True)


def _jobs(jobs, n_notebooks: int) -> int:
    if jobs is None:
        jobs = os.cpu_count() or 1
    else:
        try:
            whole = None if isinstance(jobs, bool) else operator.index(jobs)
        except TypeError:
            whole = None
        if whole is None or whole < 1:
            raise ReportError(f"jobs = {jobs!r}, expected None (every core) or a whole "
                              "number >= 1")
        jobs = whole
    return max(1, min(jobs, n_notebooks))


def _run_notebooks(notebooks: list[Path], parts: Path, timeout: int, jobs: int, done) -> None:
    """Run ``notebooks``, ``jobs`` at a time, each writing its records into ``parts / stem``.

    ``done(k, nb, seconds)`` is called in this thread as notebook ``k`` (its place in
    ``notebooks``) finishes. On the first
    failure (or Ctrl-C, or SIGTERM) the notebooks not started are dropped, the kernels of
    those running are killed (:class:`~safecbf.pages.execute.RunningKernels`), and the error is
    raised once every thread has ended (a second Ctrl-C does not cut that short).
    """
    from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait

    from jupyter_client.connect import LocalPortCache

    from .execute import _one_line

    kernels = RunningKernels()
    LocalPortCache.instance()  # jupyter_client's guard against two kernels on one port: made
    #                            here, not by two threads starting kernels at the same moment

    def run(path: Path):
        if kernels.stopped:  # the build is ending: start no other kernel
            return None
        (parts / path.stem).mkdir()  # fails, rather than making it again, once tmp is gone
        t0 = time.perf_counter()
        try:
            nb = run_notebook(path, parts / path.stem, timeout, kernels=kernels)
        except NotebookError:
            raise
        except Exception as exc:  # the kernel did not start, the file is no notebook, ...
            raise NotebookError(f"notebook {path.name} failed: {type(exc).__name__}: "
                                f"{_one_line(str(exc))}", path.name, None) from exc
        return nb, time.perf_counter() - t0

    # Ctrl-C raises KeyboardInterrupt here even in a process that inherited SIGINT ignored
    # (started in the background by a shell), as it did when this thread ran the kernels.
    main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, signal.default_int_handler) if main else None
    pool = ThreadPoolExecutor(max_workers=jobs, thread_name_prefix="safecbf-notebook")
    try:
        futures = {pool.submit(run, path): k for k, path in enumerate(notebooks)}
        pending = set(futures)
        while pending:
            finished, pending = wait(pending, return_when=FIRST_COMPLETED)
            for future in sorted(finished, key=futures.get):
                try:
                    nb, seconds = future.result()
                except NotebookError as exc:
                    raise ReportError(str(exc), exc.notebook, exc.cell) from None
                done(futures[future], nb, seconds)
    except BaseException:
        while True:  # every thread ended before the caller removes what they write into
            try:
                pool.shutdown(wait=False, cancel_futures=True)  # none starts from now on
                kernels.stop()
                pool.shutdown(wait=True)
                break
            except KeyboardInterrupt:
                continue
        raise
    finally:
        if main:
            signal.signal(signal.SIGINT, previous)
    pool.shutdown(wait=True)


def _merge_records(parts: Path, records: Path, notebooks: list[Path]) -> None:
    """Move each notebook's records into ``records``; a record written twice is an error."""
    written: dict[str, str] = {}
    for path in notebooks:
        part = parts / path.stem
        if not part.is_dir():
            continue
        for f in sorted(part.iterdir()):
            if f.name in written:
                raise ReportError(f"notebooks {written[f.name]} and {path.name} both wrote "
                                  f"the record {f.name}; each record belongs to one notebook",
                                  path.name)
            written[f.name] = path.name
            os.replace(f, records / f.name)
    shutil.rmtree(parts, ignore_errors=True)


def _notebook_page(env, sequence: list[dict], k: int, nb, stem: str, edition: str) -> str:
    """Notebook ``k``'s page, with the navigation of its place (after the course page)."""
    return _notebook_html(nb, stem, _nav(env, sequence, k + 1), edition,
                          bottom=_nav(env, sequence, k + 1, bottom=True))


def _finish_pages(env, converted: dict, notebooks: list[Path], records: Path,
                  edition: str) -> dict:
    """Add the course and mathematics pages to the notebooks' and fill every page's caveats.

    ``converted`` maps each notebook's page name to its HTML. Raises :class:`ReportError`
    for a page citing a measurement that no notebook of the build recorded.
    """
    pages = {path.stem: f"{path.stem}.html" for path in notebooks}
    sequence = _sequence([{"href": p, "title": k} for k, p in pages.items()])
    out = dict(converted)
    out["course.html"] = _course_html(env, notebooks, pages, sequence, edition)
    out["mathematics.html"] = _mathematics_html(env, sequence)
    measured = site.measurements(records)
    return {name: site.fill_measurements(html, measured, name, ReportError)
            for name, html in out.items()}


def render_pages(executed: dict, notebooks: list[Path], records, edition: str) -> dict:
    """Render every page but the index from executed notebooks and a build's records.

    Parameters
    ----------
    executed : dict
        Notebook stem -> executed notebook (``build_report(executed=...)`` fills one).
    notebooks : list of Path
        The notebooks, in the report's order.
    records : str or Path
        The build's records.
    edition : {"student", "teacher"}

    Returns
    -------
    dict
        Page file name -> HTML, as the build writes them (the tests render the teacher's
        edition of a student's build this way, without running a notebook again).
    """
    env = _jinja()
    pages = {path.stem: f"{path.stem}.html" for path in notebooks}
    sequence = _sequence([{"href": p, "title": k} for k, p in pages.items()])
    converted = {pages[path.stem]: _notebook_page(env, sequence, k, executed[path.stem],
                                                  path.stem, edition)
                 for k, path in enumerate(notebooks)}
    return _finish_pages(env, converted, notebooks, Path(records), edition)


def _build_into(tmp: Path, notebooks: list[Path], timeout: int, edition: str,
                start: float, executed: dict | None = None, jobs: int = 1) -> None:
    records = tmp / "records"
    records.mkdir()
    parts = tmp / "records-of"  # a directory per notebook: they run at once
    parts.mkdir()
    env = _jinja()
    pages = {path.stem: f"{path.stem}.html" for path in notebooks}
    page_list = [{"href": p, "title": k} for k, p in pages.items()]
    sequence = _sequence(page_list)  # the course page, the notebooks, the mathematics
    timings = {}
    converted = {}  # notebook page -> HTML
    width = max((len(p.stem) for p in notebooks), default=0)

    def done(k: int, nb, seconds: float) -> None:
        path = notebooks[k]
        timings[path.stem] = seconds
        if executed is not None:
            executed[path.stem] = nb
        # converted now, while the other notebooks run; written once the records are in
        converted[pages[path.stem]] = _notebook_page(env, sequence, k, nb, path.stem, edition)
        _progress(f"[{len(timings)}/{len(notebooks)}] {path.stem:{width}s} {seconds:5.1f} s")

    _run_notebooks(notebooks, parts, timeout, jobs, done)
    _merge_records(parts, records, notebooks)
    timings = {path.stem: timings[path.stem] for path in notebooks}  # in the notebooks' order
    for name, html in _finish_pages(env, converted, notebooks, records, edition).items():
        (tmp / name).write_text(html, encoding="utf-8")
    _copy_mathjax(tmp)
    shutil.copy(REPORTS / "style.css", tmp / "style.css")
    index = render_index(records, timings, pages, time.perf_counter() - start, edition)
    (tmp / "index.html").write_text(index, encoding="utf-8")
    _write_marker(tmp)


def build_report(out="reports/build", notebooks: list[Path] | None = None,
                 timeout: int = 600, edition: str = "student",
                 executed: dict | None = None, jobs: int | None = None) -> Path:
    """Execute the notebooks, convert them, and write the report to ``out``.

    Parameters
    ----------
    out : str or Path
        Target directory: new, empty, or holding an earlier report (anything else is
        refused); replaced only when the whole build succeeds.
    notebooks : list of Path, optional
        Notebooks to run, in the report's order, with distinct file names (default: every
        ``notebooks/*.ipynb``).
    timeout : int
        Seconds allowed per cell.
    edition : {"student", "teacher"}
        ``"student"`` removes the exercise answers; ``"teacher"`` shows them.
    executed : dict, optional
        Receives each executed notebook, stem -> notebook (with its outputs), for a caller
        that inspects them: the tests check the notebooks of the very build they check.
    jobs : int, optional
        Notebooks run at once, each in a kernel of its own (default: one per core). The
        pages and the index are the same for any number; only the order of the progress
        lines, one as each notebook ends, and the times differ.

    Returns
    -------
    Path
        ``out / "index.html"``.

    Raises
    ------
    ReportError
        If ``out`` is a file or holds files safecbf did not write, or a notebook failed (the
        message names it and the cell, counted from 1; the notebooks still running are
        stopped), or a record is missing or written by two notebooks, or two notebooks have
        one name, or ``jobs`` is not a whole number >= 1. The previous report is kept.
    KeyboardInterrupt
        On Ctrl-C, after removing the temporary build; the previous report is kept.
    """
    start = time.perf_counter()
    if edition not in EDITIONS:
        raise ReportError(f"edition = {edition!r}, expected one of {EDITIONS}")
    out = Path(out).resolve()
    notebooks = sorted(NOTEBOOKS.glob("*.ipynb")) if notebooks is None else \
        [Path(p) for p in notebooks]
    jobs = _jobs(jobs, len(notebooks))
    stems: dict[str, Path] = {}
    for path in notebooks:
        if path.stem in stems:
            raise ReportError(f"notebooks {stems[path.stem]} and {path} have one name, "
                              f"{path.stem!r}, and would make one page; rename one")
        stems[path.stem] = path
    _check_target(out)  # at once, before waiting for another build
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        lock = _locked(out)
        lock.__enter__()
    except OSError as exc:
        raise ReportError(f"--out {out}: cannot write in {out.parent} "
                          f"({exc.strerror or exc}); choose a directory you can write") from None
    try:
        _check_target(out)  # again: the build we waited for may have changed it
        # a damaged kernel-cache entry is discarded here, said on this console, rather than
        # by a notebook's kernel, whose stderr would fail the build
        check_cache()
        # (a build killed outright left its own, named by its process: removed here first)
        tmp = private_directory(out.parent, f"{out.name}.tmp-")
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o777 & ~umask)  # mkdtemp makes it private; a report is for reading
        try:
            _build_into(tmp, notebooks, timeout, edition, start, executed, jobs)
            swap_directory(tmp, out)
        except KeyboardInterrupt as exc:
            word = "terminated" if isinstance(exc, Terminated) else "interrupted"
            print(f"{word}: the report in {out} was not changed", file=sys.stderr, flush=True)
            raise
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    finally:
        lock.__exit__(None, None, None)
    _progress(f"report: {out / 'index.html'} ({time.perf_counter() - start:.1f} s)")
    return out / "index.html"
