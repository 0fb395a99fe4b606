"""Every classroom notebook runs as Jupyter runs it, cleanly, and records what it measured."""

import json
import re
from pathlib import Path

import nbformat
import pytest

from safecbf.pages.execute import NotebookError, run_notebook
from safecbf.study.claims import CLAIMS, PLANE_CLAIMS, judge

NOTEBOOKS = sorted((Path(__file__).parent.parent / "notebooks").glob("*.ipynb"))


def test_there_are_notebooks():
    assert len(NOTEBOOKS) == 11


@pytest.mark.notebook
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_executes_cleanly_and_records_its_claims(path, built_report):
    """Figures rendered by the inline backend; no error output, no stderr, anywhere.

    The notebook ran in the session's report build (tests/conftest.py), through
    :func:`safecbf.pages.execute.run_notebook`, which fails on any error output or stderr.
    """
    index, executed = built_report
    nb, records = executed[path.stem], index.parent / "records"
    mine = [c for c in (*CLAIMS.values(), *PLANE_CLAIMS.values()) if c.notebook == path.stem]
    for claim in mine:
        rec = json.loads((records / f"claim-{claim.key}.json").read_text())
        assert rec["verdict"] == judge(claim.key, rec["values"])  # judged, not asserted
        assert rec["criterion"] == claim.criterion and rec["measured"]
        assert f'id="{claim.section}"' in "".join(c.source for c in nb.cells), claim.section
    printed = "".join(o.get("text", "") for o in nb.cells[-1].outputs)
    if mine:
        assert all(f"{c.key}: " in printed for c in mine), printed
    else:
        assert "checks passed" in printed
    images = [o for c in nb.cells for o in c.get("outputs", [])
              if "image/png" in o.get("data", {})]
    assert images, "the inline backend rendered no figure"
    if path.stem == "05_qp2_safe_tracking":  # the team's animation, embedded offline
        html = [o["data"]["text/html"] for c in nb.cells for o in c.get("outputs", [])
                if "text/html" in o.get("data", {})]
        anim = [h for h in html if "anim-state" in h or "Animation" in h]
        assert anim and "data:image/png;base64," in anim[0], "no embedded animation"
        assert not re.search(r"(src|href)=[\"']?\s*https?://", anim[0]), \
            "the animation fetches from the web"
        assert len(anim[0]) < 1_500_000, len(anim[0])


@pytest.mark.notebook
def test_a_mathtext_error_in_a_figure_fails_the_notebook(tmp_path):
    """A legend that matplotlib cannot typeset shows up as an error output, and fails."""
    nb = nbformat.read(NOTEBOOKS[0], as_version=4)
    cell = next(i for i, c in enumerate(nb.cells) if "axhspan" in c.source)
    nb.cells[cell].source = nb.cells[cell].source.replace(r"\\leq", r"\\nosuchsymbol")
    assert r"\\nosuchsymbol" in nb.cells[cell].source
    broken = tmp_path / "broken_overview.ipynb"
    nbformat.write(nb, broken)
    with pytest.raises(NotebookError, match=rf"broken_overview.ipynb failed in cell {cell + 1}: "
                                            r".*nosuchsymbol") as info:
        run_notebook(broken)
    assert info.value.cell == cell + 1


@pytest.mark.notebook
def test_stderr_output_fails_the_notebook(tmp_path):
    nb = nbformat.v4.new_notebook(cells=[
        nbformat.v4.new_code_cell("x = 1"),
        nbformat.v4.new_code_cell("import sys; print('careful', file=sys.stderr)")])
    path = tmp_path / "noisy.ipynb"
    nbformat.write(nb, path)
    with pytest.raises(NotebookError, match=r"noisy.ipynb failed in cell 2: wrote to stderr: "
                                            r"careful"):
        run_notebook(path)


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_is_stored_without_outputs(path):
    nb = json.loads(path.read_text())
    for cell in nb["cells"]:
        if cell["cell_type"] == "code":
            assert cell["outputs"] == [] and cell["execution_count"] is None, path.name
    # nbformat 4.5 wants a unique id on every cell (a missing one is a warning now, an error later)
    ids = [cell.get("id") for cell in nb["cells"]]
    assert None not in ids and len(set(ids)) == len(ids), path.name
    nbformat.validate(nbformat.from_dict(nb))


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_has_checks_and_an_answer(path):
    nb = nbformat.read(path, as_version=4)
    assert any(c.cell_type == "markdown" and c.source.strip() == "## Checks" for c in nb.cells)
    assert any("answer" in c.metadata.get("tags", []) for c in nb.cells)
    assert not any("pip install" in c.source for c in nb.cells)


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_never_asserts_a_claim_and_points_nowhere_outside(path):
    nb = nbformat.read(path, as_version=4)
    text = "\n".join(c.source for c in nb.cells)
    checks = next(i for i, c in enumerate(nb.cells) if c.source.strip() == "## Checks")
    for cell in nb.cells[checks:]:
        if cell.cell_type == "code" and "claims.record" in cell.source:
            assert "assert " not in cell.source, "a verdict is the criterion's, not an assert's"
    for word in ("../" + "shared", "spec" + ".md", "the spec"):  # split: README test scans us
        assert word not in text.lower(), word
    for cell in nb.cells:  # an anchor glued to a heading renders the heading as "## ..."
        if cell.cell_type == "markdown":
            assert "</a>#" not in cell.source, cell.source[:60]

