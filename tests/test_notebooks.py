"""Every classroom notebook runs top to bottom in a fresh kernel, and is stored clean."""

import json
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = sorted((Path(__file__).parent.parent / "notebooks").glob("*.ipynb"))


def test_there_are_notebooks():
    assert len(NOTEBOOKS) == 7


@pytest.mark.notebook
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_executes(path, tmp_path, monkeypatch):
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.setenv("SAFECBF_RECORD_DIR", str(tmp_path))
    nb = nbformat.read(path, as_version=4)
    NotebookClient(nb, timeout=300, kernel_name="python3",
                   resources={"metadata": {"path": str(path.parent)}}).execute()
    if path.stem != "00_overview":  # every other notebook's checks record what they measured
        assert any(tmp_path.glob("claim-*.json")), "the checks recorded no claim"
    assert "checks passed" in "".join(o.get("text", "") for o in nb.cells[-1].outputs)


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
