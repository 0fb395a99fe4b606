"""The reproduction report: execute every notebook, convert to HTML, write a claims ledger.

``make report`` (``python -m safecbf report``) builds into a temporary directory beside the
target and swaps it in only when every notebook ran, so a failure leaves the previous
complete report in place. The notebooks' checks write their measurements (claims, figures,
findings) as JSON into the build; the index is composed from those records only.
"""

from __future__ import annotations

import base64
import datetime as dt
import html
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

from .analysis import RECORD_DIR_ENV
from .errors import SafeCBFError
from .scenarios import CAPTIONS, FIGURES, PAPER_CONTROLLER, PROVENANCE, REASONS, paper
from .simulate import versions

__all__ = ["ReportError", "build_report"]

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOKS = ROOT / "notebooks"
CLAIMS = [f"C{k}" for k in range(1, 10)]
#: MathJax 2 from jupyter-server-mathjax. Its HTML-CSS output needs web fonts, which a
#: browser refuses to load from file:// pages; the local config written by
#: :func:`_copy_mathjax` selects the native MathML output instead (no fonts, no network).
MATHJAX_CONFIG = "TeX-AMS-MML_HTMLorMML-full,Safe,safecbf"
MATHJAX_LOCAL_CONFIG = """MathJax.Hub.Config({menuSettings: {renderer: "NativeMML"},
  "HTML-CSS": {availableFonts: ["STIX-Web"], preferredFont: "STIX-Web", webFont: "STIX-Web",
               imageFont: null}});
MathJax.Ajax.loadComplete("[MathJax]/config/safecbf.js");
"""
HIDE_TAGS = {"answer"}
#: Our explanation, per claim, should its measurement not reproduce the paper.
WHY_NOT = {
    "C6": "In our reconstruction Fig. 3's inputs do not chatter, so there is nothing for the "
          "leader's information to remove; Fig. 4's do at the 1 ms sampling, and a ten times "
          "faster sampling removes that (see the finding above). The paper's sampling and "
          "solver details are on the missing page.",
    "C5": "Safety holds; the tracking part depends on the reconstructed leader and graph.",
}


class ReportError(SafeCBFError):
    """A notebook failed while the report was being built.

    Parameters
    ----------
    message : str
        Which notebook, which cell, which error.
    notebook : str
        The notebook's file name.
    cell : int or None
        Zero-based index of the failing cell.
    """

    def __init__(self, message: str, notebook: str, cell: int | None):
        super().__init__(message)
        self.notebook, self.cell = notebook, cell


def _execute(path: Path, record_dir: Path, timeout: int):
    import nbformat
    from nbclient import NotebookClient
    from nbclient.exceptions import CellExecutionError

    nb = nbformat.read(path, as_version=4)
    failed = {}

    def on_cell_error(cell, cell_index, execute_reply):
        failed["index"] = cell_index

    client = NotebookClient(nb, timeout=timeout, kernel_name="python3",
                            resources={"metadata": {"path": str(path.parent)}},
                            on_cell_error=on_cell_error)
    # The kernel inherits this process's environment: point it at the record directory, and
    # give it the inline backend (headless too) so that figures land in the pages; a
    # MPLBACKEND=Agg inherited from the Makefile would leave the pages without figures.
    saved = {k: os.environ.get(k) for k in (RECORD_DIR_ENV, "MPLBACKEND")}
    os.environ[RECORD_DIR_ENV] = str(record_dir)
    os.environ["MPLBACKEND"] = "module://matplotlib_inline.backend_inline"
    try:
        client.execute()
    except CellExecutionError as exc:
        idx = failed.get("index")
        last = str(exc).strip().splitlines()[-1] if str(exc).strip() else type(exc).__name__
        raise ReportError(f"notebook {path.name} failed in cell {idx}: {last}", path.name,
                          idx) from exc
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
    return nb


def _to_html(nb, title: str) -> str:
    from nbconvert import HTMLExporter
    from nbconvert.preprocessors import TagRemovePreprocessor

    exporter = HTMLExporter(template_name="lab")
    exporter.mathjax_url = f"mathjax/MathJax.js?config={MATHJAX_CONFIG}"
    exporter.register_preprocessor(TagRemovePreprocessor(remove_cell_tags=HIDE_TAGS),
                                   enabled=True)
    body, _ = exporter.from_notebook_node(nb, resources={"metadata": {"name": title}})
    # require.js is fetched from a CDN by the lab template and only serves widgets, which
    # these notebooks do not use; the report must open offline.
    return body.replace(f'<script src="{exporter.require_js_url}"></script>', "")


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


def _read(record_dir: Path, pattern: str) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(record_dir.glob(pattern))]


def _parameters_table() -> str:
    rows = []
    scs = {name: paper(name) for name in FIGURES}
    fields = [("N", lambda s: s.n_agents), ("m_hat (g = 1/m_hat)", lambda s: 1 / s.g),
              ("alpha", lambda s: s.alpha), ("beta", lambda s: s.beta),
              ("f_hat", lambda s: s.f_hat), ("p", lambda s: s.p), ("q", lambda s: s.q),
              ("v", lambda s: s.v), ("true_mass", lambda s: s.true_mass),
              ("k1", lambda s: s.k1), ("k2", lambda s: s.k2), ("eps", lambda s: s.eps),
              ("lam", lambda s: s.lam), ("rho", lambda s: s.rho),
              ("slack_weight", lambda s: s.slack_weight),
              ("adjacency", lambda s: "ring 1-2-3-4-5-1, unit weights"),
              ("leader_weights", lambda s: s.leader_weights), ("leader", lambda s: s.leader),
              ("leader_velocity_known", lambda s: s.leader_velocity_known),
              ("x1_0", lambda s: s.x1_0), ("x2_0", lambda s: s.x2_0), ("T", lambda s: s.T),
              ("dt", lambda s: s.dt),
              ("infeasibility policy", lambda s: "midpoint of the empty interval, saturated")]

    def fmt(v):
        import numpy as np

        if isinstance(v, np.ndarray):
            v = np.round(v, 3)
            return str(v[0]) if np.all(v == v[0]) else str(v.tolist())
        if isinstance(v, tuple):
            return str(list(v))
        return str(v)

    for name, get in fields:
        values = {f: fmt(get(s)) for f, s in scs.items()}
        distinct = sorted(set(values.values()), key=list(values.values()).index)
        if len(distinct) == 1:
            shown = html.escape(distinct[0])
        else:
            shown = "<br>".join(
                html.escape(f"{', '.join(f for f in FIGURES if values[f] == d)}: {d}")
                for d in distinct)
        prov = PROVENANCE[name]
        rows.append(f"<tr><td><code>{html.escape(name)}</code></td><td>{shown}</td>"
                    f"<td class='{prov}'>{prov}</td>"
                    f"<td>{html.escape(REASONS.get(name, ''))}</td></tr>")
    return ("<table><tr><th>parameter</th><th>value</th><th>provenance</th><th>note</th></tr>"
            + "".join(rows) + "</table>")


def _img(path: Path) -> str:
    data = base64.b64encode(path.read_bytes()).decode()
    return f"<img alt='{path.stem}' src='data:image/png;base64,{data}'>"


def _index(record_dir: Path, timings: dict, pages: dict, wall: float) -> str:
    claims = {r["claim"]: r for r in _read(record_dir, "claim-*.json")}
    missing = [c for c in CLAIMS if c not in claims]
    if missing:
        raise ReportError(f"no notebook recorded claim(s) {missing}", "index", None)
    verdicts = [claims[c]["verdict"] for c in CLAIMS]
    n_rep = verdicts.count("reproduced")
    ledger = []
    for c in CLAIMS:
        r = claims[c]
        link = f"{pages[r['notebook']]}#{r['section']}"
        ledger.append(
            f"<tr id='{c}'><td>{c}</td><td>{html.escape(r['statement'])}</td>"
            f"<td class='measured'>{html.escape(r['measured'])}</td>"
            f"<td class='verdict {r['verdict'].replace(' ', '-')}'>{r['verdict']}</td>"
            f"<td><a href='{link}'>{r['notebook']}</a></td></tr>")
    figures = []
    for name in FIGURES:
        png = record_dir / f"figure-{name}.png"
        if not png.exists():
            raise ReportError(f"no notebook recorded figure {name}", "index", None)
        figures.append(f"<figure>{_img(png)}<figcaption><b>{name}</b> "
                       f"({PAPER_CONTROLLER[name].upper()}): "
                       f"{html.escape(CAPTIONS[name])}</figcaption></figure>")
    findings = "".join(
        f"<li><b>{html.escape(f['title'])}.</b> {html.escape(f['text'])} "
        f"(<a href='{pages[f['notebook']]}'>{f['notebook']}</a>)</li>"
        for f in _read(record_dir, "finding-*.json"))
    not_rep = [c for c in CLAIMS if claims[c]["verdict"] != "reproduced"]
    findings += "".join(
        f"<li><b>{c} is {claims[c]['verdict']}.</b> "
        f"{html.escape(claims[c]['measured'][:1].upper() + claims[c]['measured'][1:])}. "
        f"{html.escape(WHY_NOT.get(c, ''))}</li>" for c in not_rep)
    ver = versions()
    env_rows = "".join(f"<tr><td>{html.escape(k)}</td><td>{html.escape(str(v))}</td></tr>"
                       for k, v in ver.items())
    env_rows += (f"<tr><td>machine</td><td>{html.escape(platform.machine())}, "
                 f"{os.cpu_count()} cores</td></tr>"
                 f"<tr><td>date</td><td>{dt.datetime.now(dt.timezone.utc):%Y-%m-%d %H:%M UTC}"
                 f"</td></tr><tr><td>git commit</td><td>{html.escape(_git_commit())}</td></tr>")
    env_rows += "".join(f"<tr><td>notebook {html.escape(k)}</td><td>{v:.1f} s</td></tr>"
                        for k, v in timings.items())
    env_rows += f"<tr><td>report build</td><td>{wall:.1f} s</td></tr>"
    nav = " · ".join(f"<a href='{p}'>{html.escape(k)}</a>" for k, p in pages.items())
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<title>safecbf: reproduction report</title>
<script type="text/x-mathjax-config">
MathJax.Hub.Config({{tex2jax: {{inlineMath: [['$','$']], displayMath: [['$$','$$']]}},
  messageStyle: 'none'}});
</script>
<script src="mathjax/MathJax.js?config={MATHJAX_CONFIG}"></script>
<style>
body {{ font-family: sans-serif; max-width: 1100px; margin: 2em auto; line-height: 1.45;
       padding: 0 1em; }}
table {{ border-collapse: collapse; margin: 1em 0; }}
td, th {{ border: 1px solid #ccc; padding: 4px 8px; vertical-align: top; font-size: 0.92em; }}
.reproduced {{ background: #dff0d8; }} .partly {{ background: #fcf8e3; }}
.not-reproduced {{ background: #f2dede; }} .paper {{ color: #2a6; }}
.reconstructed {{ color: #b60; }} figure {{ margin: 1.5em 0; }} img {{ max-width: 100%; }}
</style></head><body>
<h1>Safe consensus tracking with CBFs: a reproduction</h1>
<p>J. Fu, G. Wen, X. Yu, <i>Safe Consensus Tracking With Guaranteed Full State and Input
Constraints: A Control Barrier Function-Based Approach</i>, IEEE TAC 68(12):8075–8081, 2023.</p>
<p>Notebooks: {nav}</p>
<h2 id="summary">Summary</h2>
<ol>
<li>The paper: robots track a leader with a QP mixing a CLF consensus condition and CBF conditions
 on position, velocity and input; the exponential CBF (QP1) can become infeasible, the
 braking-distance CBF (QP2) cannot.</li>
<li>We rebuilt both controllers, an exact closed-form solver and a cvxpy + Clarabel reference that
 agree, and simulated the paper's six scenarios (parameters the missing page lacks are
 reconstructed, see below).</li>
<li>{n_rep} of the 9 claims reproduce; {', '.join(not_rep) or 'none'}
 {'do' if len(not_rep) != 1 else 'does'} not fully (see the ledger).</li>
<li>QP1 loses feasibility at t = {claims['C3']['values']['first_time']:.2f} s; QP2 keeps
 every constraint with no infeasible step in every scenario.</li>
<li>The barrier used by QP2 is $h^+_{{ri}} = p_i - x_{{i1}} - \\frac{{x_{{i2}}^2}}{{2\\gamma_i}}$, the
 braking distance at the guaranteed deceleration $\\gamma_i = q_i g_i - \\alpha_i - \\beta_i$.</li>
</ol>
<h2 id="claims">Claims ledger</h2>
<table><tr><th>#</th><th>the paper says</th><th>we measured</th><th>verdict</th><th>shown in</th></tr>
{''.join(ledger)}</table>
<h2 id="parameters">Parameters and their provenance</h2>
<p>The page of the paper that holds QP2, Theorem 4 and the start of the simulation section
(p. 8079) is missing from our source text. Every parameter printed on the surviving pages is
marked <span class="paper">paper</span>; the others are <span class="reconstructed">reconstructed</span>:
chosen by this project so that every qualitative claim can be checked, with the reason given.</p>
{_parameters_table()}
<h2 id="figures">Figures</h2>
{''.join(figures)}
<h2 id="beyond">Beyond the paper</h2><ul>{findings}</ul>
<h2 id="environment">Environment</h2><table>{env_rows}</table>
</body></html>"""


def build_report(out="reports/build", notebooks: list[Path] | None = None,
                 timeout: int = 600) -> Path:
    """Execute the notebooks, convert them, and write the report to ``out``.

    Parameters
    ----------
    out : str or Path
        Target directory; replaced only when the whole build succeeds.
    notebooks : list of Path, optional
        Notebooks to run (default: every ``notebooks/*.ipynb``).
    timeout : int
        Per-cell timeout in seconds.

    Returns
    -------
    Path
        ``out / "index.html"``.
    """
    start = time.perf_counter()
    out = Path(out).resolve()
    notebooks = sorted(NOTEBOOKS.glob("*.ipynb")) if notebooks is None else list(notebooks)
    tmp = out.parent / f"{out.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    records = tmp / "records"
    records.mkdir()
    timings, pages = {}, {}
    try:
        for k, path in enumerate(notebooks, 1):
            print(f"[{k}/{len(notebooks)}] {path.stem} ...", end=" ", flush=True)
            t0 = time.perf_counter()
            nb = _execute(path, records, timeout)
            timings[path.stem] = time.perf_counter() - t0
            pages[path.stem] = f"{path.stem}.html"
            (tmp / pages[path.stem]).write_text(_to_html(nb, path.stem), encoding="utf-8")
            print(f"{timings[path.stem]:.1f} s", flush=True)
        _copy_mathjax(tmp)
        index = _index(records, timings, pages, time.perf_counter() - start)
        (tmp / "index.html").write_text(index, encoding="utf-8")
    except BaseException:
        print("failed", file=sys.stderr)
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = out.parent / f"{out.name}.old-{os.getpid()}"
    if out.exists():
        out.rename(old)
    tmp.rename(out)
    shutil.rmtree(old, ignore_errors=True)
    print(f"report: {out / 'index.html'} ({time.perf_counter() - start:.1f} s)")
    return out / "index.html"
