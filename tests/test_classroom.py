"""The classroom scaffolding: sliders that redraw quickly, editions with and without answers."""

import re
import time
from pathlib import Path

import matplotlib.pyplot as plt
import nbformat
import pytest
from matplotlib.figure import Figure

from safecbf.pages import widgets
from safecbf.pages.report import _notebook_html

NOTEBOOKS = sorted((Path(__file__).parent.parent / "notebooks").glob("*.ipynb"))


@pytest.mark.parametrize("explorer, values", [
    (widgets.theorem1_explorer, [{"eps": 0.01}, {"eps": 0.5}]),
    (widgets.bounds_explorer, [{"p": 3.0, "rho": 1.0}, {"p": 2.0, "rho": 3.5}]),
    (widgets.braking_explorer, [{"alpha": 1.0}, {"alpha": 1.4}]),
], ids=["eps", "p-rho", "alpha"])
def test_every_slider_callback_builds_and_redraws(fig3, explorer, values, monkeypatch):
    from safecbf.study.records import HEADLESS_ENV

    monkeypatch.delenv(HEADLESS_ENV, raising=False)  # live sliders, whatever the shell says
    update = explorer(fig3)
    update(**values[0])  # first call: compiled code loads
    plt.close("all")
    for v in values:
        start = time.perf_counter()
        fig = update(**v)
        fig.canvas.draw()
        seconds = time.perf_counter() - start
        assert isinstance(fig, Figure) and fig.axes
        assert seconds < 2.0, f"{explorer.__name__}{v} took {seconds:.2f} s"  # ~0.1-0.4 s here
        plt.close(fig)
    assert widgets.sliders(update, **{k: (0.5, 1.5, 0.5) for k in values[0]}) is not None
    plt.close("all")


def test_sliders_drive_the_callback_and_stay_out_of_headless_kernels(monkeypatch):
    from safecbf.study.records import HEADLESS_ENV

    monkeypatch.delenv(HEADLESS_ENV, raising=False)
    calls = []

    def update(p=None, rho=None):
        calls.append((p, rho))

    live = widgets.sliders(update, p=(1.0, 5.0, 0.25), rho=(0.25, 4.0, 0.25))
    by_name = {w.description: w for w in live.children if hasattr(w, "min")}
    assert {k: (w.min, w.max, w.step, w.value) for k, w in by_name.items()} == {
        "p": (1.0, 5.0, 0.25, 3.0), "rho": (0.25, 4.0, 0.25, 2.25)}  # mid-range steps
    assert calls[-1] == (3.0, 2.25)  # drawn once on creation
    by_name["p"].value = 4.5        # a student moves a slider: the figure is redrawn
    assert calls[-1] == (4.5, 2.25)
    plt.close("all")
    monkeypatch.setenv(HEADLESS_ENV, "1")  # the report's and the tests' kernels
    calls.clear()
    assert widgets.sliders(update, p=(1.0, 5.0, 0.25)) is None and calls == []


def _small_notebook():
    nb = nbformat.v4.new_notebook(cells=[
        nbformat.v4.new_markdown_cell("## Exercises\n1. Predict, then run."),
        nbformat.v4.new_code_cell("print('the answer is 42')"),
    ])
    nb.cells[1].metadata["tags"] = ["answer"]
    nb.cells[1].metadata["jupyter"] = {"source_hidden": True}
    nb.cells[1].outputs = [nbformat.v4.new_output("stream", name="stdout",
                                                  text="the answer is 42\n"),
                           nbformat.v4.new_output("display_data", data={
                               "text/plain": "interactive(...)",
                               "application/vnd.jupyter.widget-view+json": {
                                   "model_id": "abc", "version_major": 2,
                                   "version_minor": 0}})]
    nb.metadata["widgets"] = {"application/vnd.jupyter.widget-state+json": {"state": {}}}
    return nb


def test_teacher_edition_shows_answers_and_student_edition_does_not():
    nb = _small_notebook()
    student = _notebook_html(nb, "small", "", "student")
    teacher = _notebook_html(nb, "small", "", "teacher")
    assert "the answer is 42" in teacher and "the answer is 42" not in student
    assert "Predict, then run" in student and "Predict, then run" in teacher
    for html in (student, teacher):  # widget views need a kernel and a CDN: dropped
        assert "widget-view" not in html and not re.search(r'src="https?://', html)


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_each_notebook_opens_with_objectives_time_prerequisites_and_references(path):
    nb = nbformat.read(path, as_version=4)
    head = "\n".join(c.source for c in nb.cells[:3])
    assert "## Learning objectives" in head and "**Prerequisites.**" in head
    assert re.search(r"\*\*Time\.\*\* about \d+ min", head), "no time estimate"
    assert "doi.org/10.1109/TAC.2023.3283697" in head and "Ames" in head


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_predictions_are_graded_before_the_run_and_answers_are_hidden(path):
    """A "Predict, then run" prompt is a graded question: the prediction is checked first."""
    from safecbf.pages import course

    nb = nbformat.read(path, as_version=4)
    roles = course.roles(nb)
    for k, (cell, role) in enumerate(zip(nb.cells, roles, strict=True)):
        if cell.cell_type == "markdown" and "Predict, then run" in cell.source:
            assert role == "prompt", f"cell {k + 1}: a prediction outside a graded question"
        if role == "answer":
            assert cell.metadata.get("jupyter", {}).get("source_hidden"), k + 1
    assert not any("mathematics.html" in c.source for c in nb.cells if c.cell_type == "markdown"), \
        "link the mathematics as ../reports/mathematics.md (JupyterLab opens it)"


def test_sliders_in_at_least_three_notebooks():
    with_sliders = [p.stem for p in NOTEBOOKS
                    if "widgets.sliders(" in p.read_text()]
    assert len(with_sliders) >= 3, with_sliders


def test_notebook_06_takes_leader_and_bounds_from_the_scenario():
    text = (Path(__file__).parent.parent / "notebooks" / "06_position_bounds.ipynb").read_text()
    assert "4 * np.cos" not in text and "cos(0.2" not in text


def test_offline_player_fetches_nothing_and_labels_its_buttons():
    import re

    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation

    from safecbf.pages import plots

    fig, ax = plt.subplots()
    (line,) = ax.plot([0.0], [0.0])
    anim = FuncAnimation(fig, lambda k: (line.set_data([0, k], [0, k]),), frames=3)
    html = plots.offline_jshtml(anim)
    plt.close(fig)
    assert "data:image/png;base64," in html
    assert not re.search(r"(src|href)=[\"']?\s*https?://", html), "the player fetches"
    assert 'class="fa' not in html  # every icon replaced by a character
