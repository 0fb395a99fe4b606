"""The course site: what each unit says about itself, links that resolve, measured caveats.

Everything the course landing page lists comes from the notebooks themselves, never from a
second list kept by hand: a unit's title is its notebook's first heading, its learning
objectives the bullets of the cell headed ``## Learning objectives``, its time the line
``**Time.** about NN min`` of that cell (absent: nothing is shown) and its prerequisites the
line ``**Prerequisites.**``. :func:`contents_markdown` gives notebook 00 the same contents as
a table, so that JupyterLab shows it too.

Notebooks link each other as ``NN_name.ipynb`` and the mathematics as
``../reports/mathematics.md#anchor``, which JupyterLab opens; :func:`rewrite_links` points
those links of a built page at the pages (``NN_name.html``, ``mathematics.html#anchor``).

A page cites a measurement of the build with ``<span data-measurement="KEY">see notebook
08</span>``; :func:`fill_measurements` replaces the span's text by the ``text`` of the record
``measurement-KEY.json`` written in the same build, and refuses a page that cites a record
nobody wrote.
"""

from __future__ import annotations

import html as _html
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import SafeCBFError

__all__ = ["Unit", "contents_markdown", "fill_measurements", "measurements",
           "rewrite_links", "unit", "units"]

ROOT = Path(__file__).resolve().parents[2]  # the repository: safecbf/pages/ is two below
NOTEBOOKS = ROOT / "notebooks"

_TIME = re.compile(r"\*\*Time\.\*\*\s*about\s+(\d+)\s*min", re.I)
_PREREQ = re.compile(r"^\*\*Prerequisites\.\*\*\s*(.*?)\s*$", re.M)
_BULLET = re.compile(r"^\s*[*-]\s+(.*?)\s*$")
_SPAN = re.compile(r'<span\s+data-measurement="([^"]*)"([^>]*)>(.*?)</span>', re.S)


@dataclass
class Unit:
    """One notebook of the course, as it describes itself.

    ``objectives`` and ``prerequisites`` are markdown (links as the notebook writes them);
    ``minutes`` is ``None`` when the notebook states no time; ``questions`` and ``points``
    count its graded questions.
    """

    stem: str
    title: str
    objectives: list[str] = field(default_factory=list)
    minutes: int | None = None
    prerequisites: str = ""
    questions: int = 0
    points: float = 0.0

    @property
    def subject(self) -> str:
        """The title without its leading ``NN ·`` (what the unit is about)."""
        return re.sub(r"^\d+\s*[·.:-]\s*", "", self.title)


def unit(path) -> Unit:
    """Read what notebook ``path`` says about itself (title, objectives, time, prerequisites).

    A notebook without these gets its file name as its title and nothing else.
    """
    import nbformat

    from .course import CourseError, questions

    path = Path(path)
    nb = nbformat.read(path, as_version=4)
    out = Unit(stem=path.stem, title=path.stem)
    markdown = [c.source for c in nb.cells if c.cell_type == "markdown"]
    for source in markdown:
        m = re.search(r"^#\s+(.+?)\s*$", source, re.M)
        if m:
            out.title = m.group(1)
            break
    head = next((s for s in markdown if re.search(r"^##\s+Learning objectives\s*$", s, re.M)),
                None)
    if head is not None:
        body = re.split(r"^##\s+Learning objectives\s*$", head, maxsplit=1, flags=re.M)[1]
        for line in body.splitlines():
            if line.startswith("**"):
                break
            m = _BULLET.match(line)
            if m:
                out.objectives.append(m.group(1))
            elif line.strip() and out.objectives:  # a bullet continued on the next line
                out.objectives[-1] += " " + line.strip()
        m = _TIME.search(head)
        out.minutes = int(m.group(1)) if m else None
        m = _PREREQ.search(head)
        out.prerequisites = m.group(1) if m else ""
    try:
        qs = questions(nb)
    except CourseError:
        qs = []  # a malformed question is the course's tests' business, not the page's
    out.questions, out.points = len(qs), sum(q.points for q in qs)
    return out


def units(notebooks=None) -> list[Unit]:
    """Return the units of ``notebooks`` (default: every ``notebooks/*.ipynb``), in order."""
    paths = sorted(NOTEBOOKS.glob("*.ipynb")) if notebooks is None else notebooks
    return [unit(p) for p in paths]


def contents_markdown(directory=None) -> str:
    """Return the contents as a markdown table, read from the notebooks in ``directory``.

    Notebook 00 shows it (``display(Markdown(site.contents_markdown()))``); its links are
    the notebooks' file names, which JupyterLab opens and the report points at the pages.
    """
    found = units(sorted(Path(directory or NOTEBOOKS).glob("*.ipynb")))
    rows = ["| notebook | what it covers | time | graded |", "|---|---|---|---|"]
    for u in found:
        time = f"{u.minutes} min" if u.minutes is not None else ""
        graded = f"{u.questions} questions, {u.points:g} points" if u.questions else ""
        rows.append(f"| [{u.stem}]({u.stem}.ipynb) | {u.subject.replace('|', '/')} | "
                    f"{time} | {graded} |")
    return "\n".join(rows)


# --------------------------------------------------------------------------- links
_HREF = re.compile(r'(\s(?:href|src))="([^"]*)"')
_NOTEBOOK_LINK = re.compile(r"^(?:\.\./notebooks/)?(\d\d_[\w-]+)\.ipynb(#.*)?$")
_MATH_LINK = re.compile(r"^(?:\.\./reports/|\.\./|\./)?mathematics\.(?:md|html)(#.*)?$")


def rewrite_link(url: str) -> str:
    """Return ``url`` as a built page links it.

    ``NN_name.ipynb#x`` becomes ``NN_name.html#x``, ``../reports/mathematics.md#x``
    becomes ``mathematics.html#x``; anything else is unchanged.
    """
    m = _NOTEBOOK_LINK.match(url)
    if m:
        return f"{m.group(1)}.html{m.group(2) or ''}"
    m = _MATH_LINK.match(url)
    if m:
        return f"mathematics.html{m.group(1) or ''}"
    return url


def rewrite_links(page: str) -> str:
    """Point every notebook and mathematics link of an HTML ``page`` at the built pages."""
    return _HREF.sub(lambda m: f'{m.group(1)}="{rewrite_link(m.group(2))}"', page)


def markdown_html(text: str) -> str:
    """Markdown (with ``$...$`` maths kept for MathJax) as HTML, links rewritten."""
    from nbconvert.filters.markdown_mistune import markdown2html_mistune

    return rewrite_links(markdown2html_mistune(text))


def inline_html(text: str) -> str:
    """One line of markdown as inline HTML (without the ``<p>`` around it)."""
    out = markdown_html(text).strip()
    m = re.fullmatch(r"<p>(.*)</p>", out, re.S)
    return m.group(1) if m else out


# --------------------------------------------------------------------------- measurements
def measurements(record_dir) -> dict[str, dict]:
    """Return the measurement records of a build, key -> record."""
    return {r["key"]: r for r in (json.loads(p.read_text())
                                  for p in sorted(Path(record_dir).glob("measurement-*.json")))}


def fill_measurements(page: str, records: dict[str, dict], name: str,
                      error: type[SafeCBFError] = SafeCBFError) -> str:
    """Fill each ``<span data-measurement="KEY">`` of ``page`` with record KEY's text.

    Raises
    ------
    error
        If the page cites a key no notebook recorded in this build (one line naming the
        key and the page ``name``).
    """
    def fill(m: re.Match) -> str:
        key = m.group(1)
        if key not in records:
            raise error(f"page {name} cites the measurement {key!r}, which no notebook "
                        f"recorded in this build (expected measurement-{key}.json)")
        return (f'<span data-measurement="{key}"{m.group(2)}>'
                f'{_html.escape(records[key]["text"], quote=False)}</span>')

    return _SPAN.sub(fill, page)


def cited(page: str) -> list[str]:
    """Return the measurement keys a page cites."""
    return [m.group(1) for m in _SPAN.finditer(page)]
