"""The course site: a landing page read from the notebooks, links that resolve, pages that fit
a 1024 px projector, and caveats filled from the build's own measurements."""

import html
import json
import re
import shutil
import textwrap
from pathlib import Path
from urllib.parse import unquote, urlsplit

import nbformat
import pytest
from markupsafe import escape

from safecbf.pages import site
from safecbf.pages.report import ROOT, ReportError, build_report, render_pages

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")

#: The only hosts a page may link outside the report: the papers' DOIs (and the publishers
#: they resolve to), the projects the report credits.
EXTERNAL_HOSTS = {"doi.org", "dx.doi.org", "arxiv.org", "github.com", "jupyter.org",
                  "www.python.org"}

_URL = re.compile(r'\s(href|src)\s*=\s*"([^"]*)"|\s(href|src)\s*=\s*\'([^\']*)\'')


@pytest.fixture(scope="module")
def build(built_report):
    return built_report[0].parent  # the session's build (tests/conftest.py)


def _ids(page: Path, cache: dict) -> set[str]:
    if page not in cache:
        text = page.read_text(encoding="utf-8")
        cache[page] = set(re.findall(r'\s(?:id|name)="([^"]+)"', text))
    return cache[page]


def dangling_links(build: Path) -> tuple[list[str], int]:
    """Every href and src of every page of ``build`` that resolves to nothing.

    A link is dangling when its file is missing, its ``#anchor`` is not an id (or name) of
    the page it points to, or it leaves the report for a host not in
    :data:`EXTERNAL_HOSTS`. ``data:`` URLs and ``javascript:`` are allowed; ``mailto:`` is
    not expected. Returns the dangling ones, as ``page: url (why)``, and the count walked.
    """
    ids: dict = {}
    bad, walked = [], 0
    for page in sorted(build.rglob("*.html")):
        if "mathjax" in page.relative_to(build).parts:
            continue  # MathJax's own test pages are not the report's
        text = page.read_text(encoding="utf-8")
        for m in _URL.finditer(text):
            url = html.unescape(m.group(2) if m.group(2) is not None else m.group(4))
            walked += 1
            parts = urlsplit(url)
            if parts.scheme in ("data", "javascript"):
                continue
            if parts.scheme in ("http", "https"):
                if parts.hostname not in EXTERNAL_HOSTS:
                    bad.append(f"{page.name}: {url} (a host outside the allowed list)")
                continue
            if parts.scheme or parts.netloc:
                bad.append(f"{page.name}: {url} (scheme {parts.scheme!r})")
                continue
            target = (page.parent / unquote(parts.path)).resolve() if parts.path else page
            if not target.exists():
                bad.append(f"{page.name}: {url} (no such file)")
                continue
            if parts.fragment and target.suffix == ".html":
                known = _ids(target, ids)
                if not {parts.fragment, unquote(parts.fragment)} & known:
                    bad.append(f"{page.name}: {url} (no id {unquote(parts.fragment)!r} in "
                               f"{target.name})")
    return bad, walked


def test_every_link_of_every_page_resolves(build):
    bad, walked = dangling_links(build)
    assert walked > 200, walked
    assert not bad, "\n".join(bad)


def test_no_link_points_at_a_notebook_or_the_markdown(build):
    """The pages link pages: notebooks' `NN_name.ipynb` and `../reports/mathematics.md`
    links are rewritten."""
    for page in sorted(build.glob("*.html")):
        text = page.read_text(encoding="utf-8")
        assert not re.search(r'href="[^"]*\.ipynb', text), page.name
        assert not re.search(r'href="[^"]*mathematics\.md', text), page.name


#: MathJax's MathML output draws these alphabets from its TeX web fonts (``MathJax_AMS``,
#: ``MathJax_Script``, ...), which the report does not ship: a page using one asks for a
#: missing font file (CI's chromium test caught ``\mathbb R``). Write the letter itself (ℝ).
FONT_ALPHABETS = re.compile(r"\\(mathbb|mathcal|mathscr|mathfrak|Bbb)\b")


def test_no_page_asks_for_a_font_the_report_does_not_ship(build):
    assert sorted((build / "mathjax" / "fonts" / "HTML-CSS").iterdir()) == [
        build / "mathjax" / "fonts" / "HTML-CSS" / "STIX-Web"]
    used = {page.name: sorted(set(FONT_ALPHABETS.findall(page.read_text(encoding="utf-8"))))
            for page in sorted(build.glob("*.html"))}
    assert not {name: found for name, found in used.items() if found}


def test_previous_and_next_at_the_top_and_the_bottom_of_every_page(build):
    notebooks = sorted(p.name for p in build.glob("[0-9][0-9]_*.html"))
    order = ["course.html", *notebooks, "mathematics.html"]
    for k, name in enumerate(order):
        text = (build / name).read_text(encoding="utf-8")
        navs = re.findall(r'<nav class="report-nav[^"]*".*?</nav>', text, re.S)
        assert len(navs) == 2, (name, len(navs))
        assert text.index(navs[1]) > text.rindex("</main>") if "</main>" in text else True
        for nav in navs:
            assert 'href="index.html"' in nav and 'href="course.html"' in nav, name
            if k > 0:
                assert f'href="{order[k - 1]}" rel="prev"' in nav, (name, nav)
            else:
                assert 'rel="prev"' not in nav, name
            if k + 1 < len(order):
                assert f'href="{order[k + 1]}" rel="next"' in nav, (name, nav)
            else:
                assert 'rel="next"' not in nav, name
    index = (build / "index.html").read_text(encoding="utf-8")
    assert 'href="course.html"' in index


def test_the_landing_page_is_read_from_the_notebooks(build):
    text = (build / "course.html").read_text(encoding="utf-8")
    units = site.units()
    assert [u.stem for u in units] == sorted(p.stem for p in (ROOT / "notebooks").glob("*.ipynb"))
    places = [text.index(f'id="unit-{u.stem}"') for u in units]
    assert places == sorted(places)  # in order
    for k, u in enumerate(units):
        end = places[k + 1] if k + 1 < len(units) else len(text)
        block = text[places[k]:end]
        assert str(escape(u.title)) in block, u.stem  # as the page's Jinja escapes it
        assert f'href="{u.stem}.html"' in block, u.stem
        assert u.objectives, f"{u.stem} has no learning objectives"
        assert block.count("<li>") >= len(u.objectives), u.stem
        if u.minutes is None:
            assert " min</span>" not in block, u.stem  # no made-up number
        else:
            assert f"about {u.minutes} min" in block, u.stem
        if u.prerequisites:
            assert "<b>Prerequisites.</b>" in block, u.stem
    for what in ("make lab", "make course", "course/student/", "course/autograder/",
                 "course/solutions/", "python -m safecbf grade", "gradebook.csv",
                 'href="index.html"'):
        assert what in text, what


def test_unit_reads_objectives_time_and_prerequisites(tmp_path):
    nb = nbformat.v4.new_notebook(cells=[
        nbformat.v4.new_markdown_cell("# 07 · A unit (claim C9)\n\nIntro."),
        nbformat.v4.new_markdown_cell(
            "## Learning objectives\n\n* derive $h$\n* compute a bound,\n  carefully\n\n"
            "**Time.** about 45 min\n\n**Prerequisites.** [05_x](05_x.ipynb); the "
            "[mathematics page](../reports/mathematics.md#s4).\n\n**References.** none")])
    path = tmp_path / "07_unit.ipynb"
    nbformat.write(nb, path)
    u = site.unit(path)
    assert (u.title, u.subject, u.minutes) == ("07 · A unit (claim C9)", "A unit (claim C9)", 45)
    assert u.objectives == ["derive $h$", "compute a bound, carefully"]
    assert u.prerequisites.startswith("[05_x](05_x.ipynb)")
    assert 'href="05_x.html"' in site.inline_html(u.prerequisites)
    assert 'href="mathematics.html#s4"' in site.inline_html(u.prerequisites)
    nb.cells[1].source = nb.cells[1].source.replace("**Time.** about 45 min\n\n", "")
    nbformat.write(nb, path)
    assert site.unit(path).minutes is None  # no time stated, none shown
    table = site.contents_markdown(tmp_path)
    assert "| [07_unit](07_unit.ipynb) | A unit (claim C9) |  |" in table


def test_links_are_rewritten_to_pages():
    page = ('<a href="03_constraint_families.ipynb#q1">x</a> <a href="../reports/mathematics.md">m'
            '</a> <a href="../reports/mathematics.md#%C2%A74-The">m</a> '
            '<a href="https://doi.org/10.1/x">d</a> <img src="data:image/png;base64,AA">')
    out = site.rewrite_links(page)
    assert 'href="03_constraint_families.html#q1"' in out
    assert 'href="mathematics.html"' in out and 'href="mathematics.html#%C2%A74-The"' in out
    assert 'href="https://doi.org/10.1/x"' in out and 'src="data:image/png;base64,AA"' in out


def test_overview_shows_the_contents_and_its_caveats(build):
    text = (build / "00_overview.html").read_text(encoding="utf-8")
    for u in site.units():
        if u.stem != "00_overview":
            assert f'href="{u.stem}.html"' in text, u.stem
    records = site.measurements(build / "records")
    for key, notebook in (("caveat-c3-robustness", "08_robustness"),
                          ("caveat-qp2-held-input", "07_sampled_data")):
        span = re.search(rf'<span data-measurement="{key}"[^>]*>(.*?)</span>', text, re.S)
        assert span, key
        assert span.group(1) == html.escape(records[key]["text"], quote=False), key
        assert f'href="{notebook}.html"' in text[span.end():span.end() + 400], key


@pytest.fixture(scope="module")
def teacher_build(built_report, tmp_path_factory):
    """The teacher's edition of the session's build: its pages rendered from the very
    notebooks the build executed (no notebook runs again), beside the build's files."""
    index, executed = built_report
    build = index.parent
    out = tmp_path_factory.mktemp("teacher") / "build"
    out.mkdir()
    for f in build.iterdir():  # the index, records, MathJax and stylesheet: the build's
        if f.suffix != ".html" or f.name == "index.html":
            (out / f.name).symlink_to(f)
    notebooks = sorted((ROOT / "notebooks").glob("*.ipynb"))
    for name, text in render_pages(executed, notebooks, build / "records", "teacher").items():
        (out / name).write_text(text, encoding="utf-8")
    return out


def test_every_link_of_the_teachers_edition_resolves(teacher_build):
    bad, walked = dangling_links(teacher_build)
    assert walked > 200, walked
    assert not bad, "\n".join(bad)


def _report_cells(nb):
    return [c for c in nb.cells if "report" in c.metadata.get("tags", []) and
            c.cell_type == "code" and c.source.strip()]


def test_report_cells_are_on_the_teachers_pages_only(built_report, teacher_build):
    """Cells tagged `report` are hidden on the student's pages and shown on the teacher's:
    each one's printed output is on the teacher's page only, and the teacher's page has at
    least that many more code cells."""
    build, executed = built_report[0].parent, built_report[1]
    tagged = {stem: _report_cells(nb) for stem, nb in executed.items() if _report_cells(nb)}
    assert "00_overview" in tagged, sorted(tagged)
    for stem, cells in tagged.items():
        student = (build / f"{stem}.html").read_text(encoding="utf-8")
        teacher = (teacher_build / f"{stem}.html").read_text(encoding="utf-8")
        count = 'class="jp-Cell jp-CodeCell'
        assert teacher.count(count) - student.count(count) >= len(cells), stem
        for cell in cells:
            printed = [line.strip() for o in cell.outputs if o.get("output_type") == "stream"
                       for line in o.get("text", "").splitlines() if len(line.strip()) > 8]
            for line in printed[:3]:
                shown = html.escape(line, quote=False)
                assert shown in teacher and shown not in student, (stem, line)


def _replay(path: Path, records: Path, markdown: str, measurement: dict | None = None):
    """A notebook that replays a build's records, adds ``measurement`` and shows ``markdown``."""
    src = textwrap.dedent(f"""
        import os, shutil
        from pathlib import Path
        from safecbf.study.analysis import record_measurement
        src, dst = Path({str(records)!r}), Path(os.environ["SAFECBF_RECORD_DIR"])
        for f in src.iterdir():
            if not f.name.startswith("measurement-caveat-"):
                shutil.copy(f, dst / f.name)
        for key, text in {measurement or {}!r}.items():
            record_measurement(key, text, {{}})
        """)
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_markdown_cell(markdown),
                                         nbformat.v4.new_code_cell(src)])
    nbformat.write(nb, path)
    return path


def test_a_measured_span_is_filled_from_this_build(build, tmp_path):
    nb = _replay(tmp_path / "replay.ipynb", build / "records",
                 'It holds (<span data-measurement="my-key">see notebook 08</span>).',
                 {"my-key": "In 3 of 200 scenarios <then> some."})
    index = build_report(tmp_path / "out", notebooks=[nb])
    page = (index.parent / "replay.html").read_text(encoding="utf-8")
    assert '<span data-measurement="my-key">In 3 of 200 scenarios &lt;then&gt; some.</span>' \
        in page
    assert "see notebook 08" not in page
    record = json.loads((index.parent / "records" / "measurement-my-key.json").read_text())
    assert record["text"].startswith("In 3 of 200")


def test_a_span_without_its_measurement_stops_the_build(build, tmp_path):
    nb = _replay(tmp_path / "replay.ipynb", build / "records",
                 'Caveat: <span data-measurement="nobody-wrote-this">see notebook 08</span>.')
    out = tmp_path / "out"
    with pytest.raises(ReportError, match=r"^page replay.html cites the measurement "
                                          r"'nobody-wrote-this', which no notebook recorded "
                                          r"in this build \(expected "
                                          r"measurement-nobody-wrote-this.json\)$"):
        build_report(out, notebooks=[nb])
    assert not out.exists()  # nothing written, nothing left behind
    assert sorted(p.name for p in tmp_path.iterdir()) == ["replay.ipynb"]


#: Run in each page: horizontal overflow of the document, elements wider than the viewport
#: that no scrolling box of their own contains, and images not decoded.
_LAYOUT_JS = """() => {
  const doc = document.documentElement, vw = doc.clientWidth;
  const clipped = (el) => {
    for (let a = el.parentElement; a && a !== document.body; a = a.parentElement) {
      const o = getComputedStyle(a).overflowX;
      if (o === 'auto' || o === 'scroll' || o === 'hidden' || o === 'clip') return true;
    }
    return false;
  };
  const wide = [];
  for (const el of document.body.querySelectorAll('*')) {
    const r = el.getBoundingClientRect();
    if (r.width === 0 || getComputedStyle(el).position === 'fixed') continue;
    if ((r.right > vw + 1 || r.left < -1) && !clipped(el))
      wide.push(el.tagName + '.' + el.className + ' ' + Math.round(r.left) + '..'
                + Math.round(r.right));
  }
  const images = Array.from(document.images).map(i => [i.alt || i.src.slice(0, 40),
                                                        i.complete, i.naturalWidth]);
  return {scroll: doc.scrollWidth, client: vw, wide: wide.slice(0, 10), nwide: wide.length,
          images: images};
}"""


@pytest.mark.browser
@pytest.mark.skipif(CHROMIUM is None, reason="Debian's chromium is not installed")
def test_pages_fit_a_1024_px_projector(build):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(
            executable_path=CHROMIUM,
            args=["--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--no-first-run"])
        page = browser.new_page(viewport={"width": 1024, "height": 768})
        problems = {}
        for name in ("course.html", "04_qp1_infeasibility.html", "05_qp2_safe_tracking.html"):
            page.goto((build / name).as_uri())
            page.wait_for_function(
                "() => window.MathJax && MathJax.Hub && MathJax.Hub.queue.pending === 0",
                timeout=60_000)
            got = page.evaluate(_LAYOUT_JS)
            undecoded = [i for i in got["images"] if not (i[1] and i[2] > 0)]
            if got["scroll"] > got["client"] or got["nwide"] or undecoded:
                problems[name] = {k: got[k] for k in ("scroll", "client", "wide")} | {
                    "undecoded": undecoded}
            if name != "course.html":
                assert got["images"], name
        browser.close()
    assert not problems, problems
