"""The course: assignments built from the notebooks, graded by otter, into one gradebook.

The small tests build a course from a notebook written here (two questions, an answer cell
and a report cell) and grade it; the course tests build the course from the repository's
notebooks and grade, for every graded notebook, its solutions (full marks), its untouched
student notebook (zero, and it runs without error) and its solutions with every planted
mistake (zero on every question, while the public tests pass: the mistakes are plausible).
"""

import contextlib
import json
import re
import shutil
import zipfile
from pathlib import Path

import nbformat
import pandas as pd
import pytest

from safecbf.pages import course
from safecbf.pages.course import CourseError

ROOT = Path(__file__).parent.parent
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
GRADED = [p for p in NOTEBOOKS if p.stem[:2] in {f"{k:02d}" for k in range(1, 11)}]

v4 = nbformat.v4


def _text(path: Path) -> str:
    """Every cell's source and the whole notebook's JSON (metadata included), as text."""
    nb = nbformat.read(path, as_version=4)
    return "\n".join(c.source for c in nb.cells) + "\n" + path.read_text()


def _question(name, points, prompt, solution, public, hidden, mistake):
    sol = v4.new_code_cell(solution)
    sol.metadata["safecbf"] = {"mistake": dict(zip(("old", "new"), mistake, strict=True))}
    return [
        v4.new_raw_cell(f"# BEGIN QUESTION\nname: {name}\npoints: {points}"),
        v4.new_markdown_cell(prompt),
        v4.new_raw_cell("# BEGIN SOLUTION"), sol, v4.new_raw_cell("# END SOLUTION"),
        v4.new_raw_cell("# BEGIN TESTS"),
        v4.new_code_cell('""" # BEGIN TEST CONFIG\npoints: 0\n""" # END TEST CONFIG\n' + public),
        v4.new_code_cell(f'""" # BEGIN TEST CONFIG\nhidden: true\npoints: {points}\n'
                         '""" # END TEST CONFIG\n' + hidden),
        v4.new_raw_cell("# END TESTS"), v4.new_raw_cell("# END QUESTION"),
    ]


def small_notebook():
    """Two graded questions on the paper's braking distance, an answer and a report cell."""
    cells = [
        v4.new_markdown_cell("# 01 · Braking\n\n[the mathematics](../reports/mathematics.md#s2)"),
        v4.new_code_cell("from safecbf.model.scenarios import paper\nsc = paper('fig3')\n"
                         "a = float(sc.g[0] * sc.q[0] - sc.alpha[0])  # usable deceleration"),
        v4.new_code_cell("b = 7.0  # the lesson's, which no solution uses"),
        *_question("q1", 2, "Define `distance`, the braking distance from speed 2.",
                   "# BEGIN SOLUTION\ndistance = 2.0 ** 2 / (2 * a)\n"
                   "print(f'from speed 2 the agent stops within {distance:.3f}')\n"
                   "# END SOLUTION",
                   "assert isinstance(distance, float)",
                   "assert abs(distance - 4.0 / (2 * a)) < 1e-12",
                   ("/ (2 * a)", "/ a")),
        *_question("q2", 3, "Define `speeds`, the speeds from which the agent stops in 1.",
                   "speeds = (2 * a * 1.0) ** 0.5  # SOLUTION",
                   "assert isinstance(speeds, float)",
                   "assert abs(speeds - (2 * a) ** 0.5) < 1e-12",
                   ("(2 * a * 1.0)", "(a * 1.0)")),
        v4.new_code_cell("print('THE-ANSWER-TEXT')", metadata={"tags": ["answer"]}),
        v4.new_code_cell("print('REPORT-ONLY')", metadata={"tags": ["report"]}),
        v4.new_code_cell("print('the lesson goes on')"),
    ]
    nb = v4.new_notebook(cells=cells)
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3",
                                 "language": "python"}
    return nb


@pytest.fixture(scope="module")
def small_course(tmp_path_factory):
    d = tmp_path_factory.mktemp("small")
    (d / "notebooks").mkdir()
    nbformat.write(small_notebook(), d / "notebooks" / "01_braking.ipynb")
    lesson = v4.new_notebook(cells=[v4.new_markdown_cell("# 00 · A lesson"),
                                    v4.new_code_cell("print(1)", metadata={"tags": ["report"]})])
    nbformat.write(lesson, d / "notebooks" / "00_lesson.ipynb")
    lines = []
    out = course.build_course(d / "course", notebooks=sorted((d / "notebooks").glob("*")),
                              progress=lines.append)
    return d, out, lines


def test_roles_and_questions_of_a_notebook():
    nb = small_notebook()
    roles = course.roles(nb)
    assert roles.count("solution") == 2 and roles.count("test") == 4
    assert roles.count("answer") == 1 and roles.count("report") == 1
    qs = course.questions(nb)
    assert [(q.name, q.points, q.public, q.hidden) for q in qs] == [
        ("q1", 2.0, 1, 1), ("q2", 3.0, 1, 1)]


@pytest.mark.parametrize("cut, message", [
    (lambda cells: [c for c in cells if c.source != "# END SOLUTION"][:], "END QUESTION"),
    (lambda cells: cells[:-4], "never ended"),
    (lambda cells: [v4.new_raw_cell("# END TESTS"), *cells], "without its"),
])
def test_unbalanced_blocks_are_one_line_errors(cut, message):
    nb = small_notebook()
    nb.cells = cut(nb.cells)
    with pytest.raises(CourseError, match=message) as info:
        course.questions(nb)
    assert "\n" not in str(info.value) and isinstance(info.value, ValueError)


def test_student_page_has_scaffolds_and_no_answer_teacher_page_has_everything():
    nb = small_notebook()
    student = course.for_edition(nb, "student")
    teacher = course.for_edition(nb, "teacher")
    s_text = "\n".join(c.source for c in student.cells)
    t_text = "\n".join(c.source for c in teacher.cells)
    assert "distance = ...\n" not in s_text and "...\n" in s_text + "\n"
    assert "speeds = ..." in s_text
    for secret in ("2.0 ** 2 / (2 * a)", "THE-ANSWER-TEXT", "REPORT-ONLY", "hidden: true",
                   "BEGIN QUESTION"):
        assert secret not in s_text, secret
    for shown in ("2.0 ** 2 / (2 * a)", "THE-ANSWER-TEXT", "REPORT-ONLY",
                  "speeds = (2 * a * 1.0) ** 0.5"):
        assert shown in t_text, shown
    assert "BEGIN SOLUTION" not in t_text and "# SOLUTION" not in t_text
    assert "the lesson goes on" in s_text and "the lesson goes on" in t_text


def test_course_holds_student_autograder_and_solutions(small_course):
    d, out, lines = small_course
    assert lines[-1].startswith("course: ") and any("2 graded questions" in x for x in lines)
    assert sorted(p.name for p in (out / "student").iterdir()) == [
        "00_lesson.ipynb", "01_braking.ipynb", "mathematics.md"]
    student = _text(out / "student" / "01_braking.ipynb")
    for secret in ("2.0 ** 2 / (2 * a)", "THE-ANSWER-TEXT", "REPORT-ONLY", '"mistake"',
                   "(2 * a) ** 0.5) < 1e-12"):  # the hidden test's text
        assert secret not in student, secret
    assert 'grader.check("q1")' in student and "speeds = ..." in student
    assert "](mathematics.md#s2)" in student  # the copy beside it opens in JupyterLab
    assert "print(1)" not in _text(out / "student" / "00_lesson.ipynb")
    solutions = _text(out / "solutions" / "01_braking.ipynb")
    assert "THE-ANSWER-TEXT" in solutions and "2.0 ** 2 / (2 * a)" in solutions
    with zipfile.ZipFile(out / "autograder" / "01_braking.zip") as z:
        names = z.namelist()
        assert {"tests/q1.py", "tests/q2.py", "otter_config.json"} <= set(names)
        assert "hidden': True" in z.read("tests/q1.py").decode()
        assert any(n.startswith("files/safecbf-") for n in names)
        env = z.read("environment.yml").decode()  # the requirements, as Gradescope installs
        assert "- /autograder/source/files/safecbf-" in env and "- numba==" in env
        assert "python=3.11" in env  # the Python environment.txt pins
    marker = json.loads((out / course.COURSE_MARKER).read_text())
    assert "student/01_braking.ipynb" in marker["files"]


def test_a_course_is_replaced_only_while_every_file_is_as_written(small_course, tmp_path):
    d, out, _ = small_course
    copy = tmp_path / "course"
    shutil.copytree(out, copy)
    course.build_course(copy, notebooks=[d / "notebooks" / "01_braking.ipynb"],
                        progress=lambda _: None)  # unchanged: replaced
    assert not (copy / "student" / "00_lesson.ipynb").exists()
    saved = copy / "student" / "01_braking.ipynb"
    saved.write_text(saved.read_text().replace("speeds = ...", "speeds = 1.0"))
    (copy / "student" / ".OTTER_LOG").write_text("x")  # what grader.check leaves
    (copy / "student" / "mine").mkdir()
    with pytest.raises(CourseError, match=r"changed since safecbf wrote them: student/01_"
                       r"braking.ipynb; not written by safecbf: student/.OTTER_LOG, "
                       r"student/mine/ \(Jupyter's"):
        course.build_course(copy, notebooks=[d / "notebooks" / "01_braking.ipynb"])
    assert "speeds = 1.0" in saved.read_text()  # the student's work is kept
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(CourseError, match="did not write .notes.txt."):
        course.build_course(foreign, notebooks=[d / "notebooks" / "01_braking.ipynb"])
    assert (foreign / "notes.txt").read_text() == "mine"


def _submit(root: Path, student: str, nb) -> None:
    (root / student).mkdir(parents=True, exist_ok=True)
    nbformat.write(nb, root / student / "01_braking.ipynb")


def test_grade_gives_the_expected_gradebook(small_course, tmp_path):
    d, out, _ = small_course
    solutions = nbformat.read(out / "solutions" / "01_braking.ipynb", as_version=4)
    student = nbformat.read(out / "student" / "01_braking.ipynb", as_version=4)
    subs = tmp_path / "subs"
    _submit(subs, "section1/alice", solutions)  # a folder of folders: the student's path
    _submit(subs, "bob", student)
    nbformat.write(solutions, subs / "bob" / "01_braking-Copy1.ipynb")  # a duplicate
    _submit(subs, "carol", course.with_mistakes(solutions, ["q1"]))
    raising = course.with_mistakes(solutions, [])
    first = next(c for c in raising.cells if c.source.startswith("speeds"))
    first.source = "raise RuntimeError('a student error')\n" + first.source
    _submit(subs, "dave", raising)
    (subs / "erin").mkdir()
    (subs / "erin" / "01_braking.ipynb").write_text("{not a notebook")
    own = course.with_mistakes(solutions, [])  # a right answer through the lesson's `b`
    cell = next(c for c in own.cells if "distance = 2.0 ** 2" in c.source)
    cell.source = cell.source.replace("distance = 2.0 ** 2 / (2 * a)",
                                      "distance = 2.0 ** 2 / (2 * a) + b - 7.0")
    _submit(subs, "fay", own)
    nbformat.write(solutions, subs / "hal.ipynb")  # renamed, and not in a folder
    lines = []
    table = course.grade(subs, tmp_path / "gradebook.csv", autograder=out / "autograder",
                         progress=lines.append)
    assert len(lines) == 8 and all(re.match(r"\[\d/8\] [\w/]+ [\w-]+\.ipynb", x) for x in lines)
    got = table.set_index("student")
    assert list(got.columns) == ["01_braking:q1", "01_braking:q2", "01_braking:total",
                                 "total", "max", "messages"]
    expected = {"section1/alice": (2, 3), "bob": (0, 0), "carol": (0, 3), "dave": (2, 0),
                "erin": (0, 0), "fay": (2, 3), "hal": (2, 3)}
    assert sorted(got.index) == sorted(expected)
    for who, (q1, q2) in expected.items():
        row = got.loc[who]
        assert (row["01_braking:q1"], row["01_braking:q2"]) == (q1, q2), (who, row)
        assert row["total"] == q1 + q2 and row["max"] == 5
    for who in ("section1/alice", "carol", "fay", "hal"):
        assert got.loc[who, "messages"] == "", (who, got.loc[who, "messages"])
    assert "graded 01_braking.ipynb (named as assigned" in got.loc["bob", "messages"]
    assert "also submitted 01_braking-Copy1.ipynb" in got.loc["bob", "messages"]
    assert "raised RuntimeError: a student error" in got.loc["dave", "messages"]
    assert "could not be graded" in got.loc["erin", "messages"]
    on_disk = pd.read_csv(tmp_path / "gradebook.csv", keep_default_na=False)
    assert list(on_disk["student"]) == sorted(expected)
    assert (tmp_path / "gradebook.csv").stat().st_mode & 0o044  # readable by the class


def test_points_of_a_question_as_otter_scores_them(tmp_path):
    import zipfile

    tests = {"q1": {"name": "q1", "points": None, "suites": [{"cases": [
                 {"code": ">>> 1", "points": 2}, {"code": ">>> 2", "points": 1}]}]},
             "q2": {"name": "q2", "points": None, "suites": [{"cases": [
                 {"code": ">>> 1"}, {"code": ">>> 2"}]}]},
             "q10": {"name": "q10", "points": [1, 2], "suites": []}}
    with zipfile.ZipFile(tmp_path / "a.zip", "w") as z:
        for name, test in tests.items():
            z.writestr(f"tests/{name}.py", f"OK_FORMAT = True\ntest = {test!r}\n")
    assert course._max_points(tmp_path / "a.zip") == {"q1": 3.0, "q10": 3.0, "q2": 2.0}
    assert sorted(["q10", "q2", "q1"], key=course._natural) == ["q1", "q2", "q10"]
    nb = small_notebook()
    nb.cells[3].source = "# BEGIN QUESTION\nname: q1\npoints: : 2"
    with pytest.raises(CourseError, match=r"cell 4: the question's config") as info:
        course.questions(nb)
    assert "\n" not in str(info.value)


def test_grade_refuses_to_write_over_a_file_that_is_not_a_gradebook(small_course, tmp_path):
    _, out, _ = small_course
    mine = tmp_path / "grades.csv"
    mine.write_text("name,grade\nalice,A\n")
    (tmp_path / "subs").mkdir()
    nbformat.write(small_notebook(), tmp_path / "subs" / "alice.ipynb")
    with pytest.raises(CourseError, match="is not a gradebook"):
        course.grade(tmp_path / "subs", mine, autograder=out / "autograder")
    assert mine.read_text() == "name,grade\nalice,A\n"
    with pytest.raises(CourseError, match="no autograder zip"):
        course.grade(tmp_path / "subs", tmp_path / "g.csv", autograder=tmp_path)
    with pytest.raises(CourseError, match="no such directory"):
        course.grade(tmp_path / "nothing", tmp_path / "g.csv", autograder=out / "autograder")


def test_a_planted_mistake_must_be_in_its_cell_once():
    nb = small_notebook()
    sol = next(c for c in nb.cells if "distance =" in c.source and c.cell_type == "code")
    sol.metadata["safecbf"]["mistake"]["old"] = "not in the cell"
    with pytest.raises(CourseError, match="occurs 0 times"):
        course.with_mistakes(nb)
    with pytest.raises(CourseError, match=r"no planted mistake for question\(s\) \['q9'\]"):
        course.with_mistakes(small_notebook(), ["q9"])


# --------------------------------------------------------------------------- the real course
def _solution_lines(nb) -> list[str]:
    """Lines of the solutions (what the scaffolds replace), long enough to be telling.

    Without otter's markers (as the teacher's edition shows them); a line the lesson itself
    shows in a cell outside the questions is no secret and is left out.
    """
    roles = course.roles(nb)
    lesson = "\n".join(c.source for c, r in zip(nb.cells, roles, strict=True) if r == "plain")
    lines = []
    for cell, role in zip(nb.cells, roles, strict=True):
        if role == "solution" and cell.cell_type == "code":
            scaffold = set(course.scaffold(cell.source).split("\n"))
            lines += [course._unmarked(x).strip() for x in cell.source.split("\n")
                      if x not in scaffold and len(x.strip()) > 12
                      and not x.strip().startswith("#")]
    return [x for x in lines if x and x not in lesson]


@pytest.mark.parametrize("path", GRADED, ids=lambda p: p.stem)
def test_each_notebook_is_an_assignment_with_plausible_mistakes(path):
    nb = nbformat.read(path, as_version=4)
    qs = course.questions(nb)
    assert len(qs) >= 2, f"{path.stem}: {len(qs)} graded questions"
    for q in qs:
        assert q.public >= 1 and q.hidden == 1, (q.name, q.public, q.hidden)
    cells = nb.cells
    roles = course.roles(nb)
    mistakes = {}
    for k, (cell, role) in enumerate(zip(cells, roles, strict=True)):
        m = cell.metadata.get("safecbf", {}).get("mistake")
        if m is not None:
            assert role == "solution", (path.stem, k)
            mistakes[course._question_of(cells, k)] = m
        if role == "test":  # public tests are worth nothing, hidden ones all the points
            cfg = re.search(r"BEGIN TEST CONFIG(.*?)END TEST CONFIG", cell.source, re.S)
            assert cfg, (path.stem, k, "a test without its config")
            hidden = "hidden: true" in cfg.group(1)
            points = float(re.search(r"points:\s*([\d.]+)", cfg.group(1)).group(1))
            assert hidden or points == 0, (path.stem, k, "a public test worth points")
    assert set(mistakes) == {q.name for q in qs}, (path.stem, sorted(mistakes))
    course.with_mistakes(nb)  # each old text once in its cell


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_report_cells_are_leaves(path):
    """A report cell is left out of student notebooks: nothing after it may need it."""
    import ast

    nb = nbformat.read(path, as_version=4)
    roles = course.roles(nb)
    defined: dict[str, int] = {}
    for k, (cell, role) in enumerate(zip(nb.cells, roles, strict=True)):
        if cell.cell_type != "code" or role in ("test", "boundary"):
            continue
        try:
            tree = ast.parse(cell.source)
        except SyntaxError:
            continue
        used = {n.id for n in ast.walk(tree) if isinstance(n, ast.Name)
                and isinstance(n.ctx, ast.Load)}
        if role not in ("report", "answer"):
            leaked = sorted(u for u in used if u in defined)
            assert not leaked, (f"cell {k + 1} uses {leaked}, defined by the report/answer "
                                f"cell {defined[leaked[0]] + 1}")
        assigned = {n.id for n in ast.walk(tree) if isinstance(n, ast.Name)
                    and isinstance(n.ctx, ast.Store)}
        for name in assigned:
            if role in ("report", "answer"):
                defined.setdefault(name, k)
            else:
                defined.pop(name, None)  # defined again by the lesson: its own from here


@pytest.fixture(scope="session")
def real_course(tmp_path_factory):
    """The course from the repository's notebooks, and three submissions per notebook."""
    d = tmp_path_factory.mktemp("course")
    out = course.build_course(d / "course", progress=lambda _: None)
    subs = d / "subs"
    for path in GRADED:
        solutions = nbformat.read(out / "solutions" / path.name, as_version=4)
        for who, nb in (("solutions", solutions), ("mistaken", course.with_mistakes(solutions)),
                        ("untouched", nbformat.read(out / "student" / path.name,
                                                    as_version=4))):
            (subs / who).mkdir(parents=True, exist_ok=True)
            nbformat.write(nb, subs / who / path.name)
    table = course.grade(subs, d / "gradebook.csv", autograder=out / "autograder",
                         progress=lambda _: None)
    return out, table.set_index("student")


@pytest.mark.course
@pytest.mark.parametrize("path", GRADED, ids=lambda p: p.stem)
def test_solutions_full_marks_untouched_zero_mistakes_caught(real_course, path):
    out, book = real_course
    cols = [c for c in book.columns if c.startswith(f"{path.stem}:q")]
    assert len(cols) >= 2, cols
    points = {c: float(book.loc["solutions", c]) for c in cols}
    qs = {q.name: q.points for q in course.questions(nbformat.read(path, as_version=4))}
    assert points == {f"{path.stem}:{q}": p for q, p in qs.items()}, "solutions: full marks"
    assert all(book.loc["untouched", c] == 0 for c in cols), "untouched: zero"
    assert all(book.loc["mistaken", c] == 0 for c in cols), \
        {c: book.loc["mistaken", c] for c in cols}
    for who in ("solutions", "untouched", "mistaken"):
        assert path.name not in book.loc[who, "messages"], (who, book.loc[who, "messages"])


@pytest.mark.course
@pytest.mark.parametrize("path", GRADED, ids=lambda p: p.stem)
def test_student_notebooks_hold_no_answer(real_course, path):
    out, _ = real_course
    teacher = nbformat.read(path, as_version=4)
    student = _text(out / "student" / path.name)
    solutions = _text(out / "solutions" / path.name)
    lines = _solution_lines(teacher)
    assert lines
    for line in lines:
        assert line not in student, line
        assert line in solutions, line
    assert '"answer"' not in student and '"report"' not in student
    assert "hidden: true" not in student and '"mistake"' not in student


def test_warm_compiles_every_controller_with_a_line_each(capsys):
    from safecbf.__main__ import main
    from safecbf.control.plane_step import PLANE_CONTROLLERS
    from safecbf.control.rows import CONTROLLERS

    assert main(["warm"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    names = list(CONTROLLERS) + [f"plane {c}" for c in PLANE_CONTROLLERS]
    assert lines[0].startswith(f"compiling {len(names)} controllers into ")
    assert [re.sub(r" \(.*", "", x) for x in lines[1:]] == [
        f"[{k}/{len(names)}] {name}: ready" for k, name in enumerate(names, 1)]


@pytest.mark.parametrize("argv, message", [
    (["grade", "no-such-dir"], "submissions no-such-dir: no such directory"),
    (["grade", ".", "--jobs", "0"], "--jobs: '0', expected a whole number >= 1"),
    (["course", "--out", "README.md"], "is a file, not a directory"),
])
def test_course_and_grade_errors_are_one_line(argv, message, capsys):
    from safecbf.__main__ import main

    with pytest.raises(SystemExit) if "--jobs" in argv else contextlib.nullcontext() as info:
        status = main(argv)
    assert (info.value.code if info is not None else status) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err, err


def test_grading_skips_the_lesson_cells_no_grade_needs(small_course):
    _, out, _ = small_course
    zip_path = out / "autograder" / "01_braking.zip"
    nb = nbformat.read(out / "student" / "01_braking.ipynb", as_version=4)
    names = course._test_names(zip_path)
    assert {"distance", "speeds", "a"} <= names
    skipped = {nb.cells[k].source for k in course.skippable(nb, names)}
    assert skipped == {"b = 7.0  # the lesson's, which no solution uses",
                       "print('the lesson goes on')"}  # `a`'s cell is kept: the tests use it
    answer = next(c for c in nb.cells if c.source == "speeds = ...")
    answer.source = "speeds = ((2 * a * 1.0) ** 0.5) * b / 7.0"  # the student uses `b`
    skipped = {nb.cells[k].source for k in course.skippable(nb, names)}
    assert skipped == {"print('the lesson goes on')"}


@pytest.mark.parametrize("source", [
    "from math import *", "np.random.seed(0)", "sys.path.insert(0, '.')",
    "plt.rcParams['font.size'] = 14", "CONTROLLERS['mine'] = c", "global k\nk = 1",
    "%time x = 1", "params.update(k=2)",
])
def test_grading_keeps_cells_whose_effect_no_name_shows(source):
    cells = [v4.new_code_cell("import numpy as np, sys\nimport matplotlib.pyplot as plt\n"
                              "from safecbf.control.rows import CONTROLLERS\nparams = {}\nc = 1"),
             v4.new_code_cell(source), v4.new_code_cell("print('a figure')"),
             v4.new_code_cell("answer = params  # SOLUTION",
                              metadata={"tags": ["otter_answer_cell"]})]
    nb = v4.new_notebook(cells=cells)
    assert course.skippable(nb, {"answer"}) == {2}, source


def test_a_lesson_cell_may_not_use_a_student_s_answer():
    nb = small_notebook()
    nb.cells.append(v4.new_code_cell("print(distance * 2)"))
    with pytest.raises(CourseError, match="cell 27 uses 'distance', the student's answer"):
        course.check_lessons(nb)
    nb.cells[-1].source = "distance = 3.0\nprint(distance * 2)"  # the lesson's own: fine
    course.check_lessons(nb)
    nb.cells[-1].source = "def f(t):\n    distance = t\n    return distance\nprint(f(2))"
    course.check_lessons(nb)  # a function's local name is not the student's answer


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_student_pages_hold_no_answer_and_no_report_cell_teacher_pages_both(path):
    """What the report's two editions show of each notebook (course.for_edition)."""
    nb = nbformat.read(path, as_version=4)
    roles = course.roles(nb)
    hidden = [c.source for c, r in zip(nb.cells, roles, strict=True)
              if r in ("answer", "report", "test") and c.source.strip()]
    student = "\n".join(c.source for c in course.for_edition(nb, "student").cells)
    teacher = "\n".join(c.source for c in course.for_edition(nb, "teacher").cells)
    for source in hidden:
        assert source not in student, source[:60]
        assert source in teacher, source[:60]
    for line in _solution_lines(nb):
        assert line not in student and line in teacher, line
    assert "BEGIN QUESTION" not in student + teacher and "# END SOLUTION" not in teacher


def test_ctrl_c_keeps_the_submissions_graded_so_far(small_course, tmp_path):
    """SIGINT after the first row: the rows so far in gradebook.partial.csv, no grader left."""
    import os
    import signal
    import subprocess
    import sys

    _, out, _ = small_course
    solutions = nbformat.read(out / "solutions" / "01_braking.ipynb", as_version=4)
    subs = tmp_path / "subs"
    for who in ("alice", "bob", "carol"):
        _submit(subs, who, solutions)
    book = tmp_path / "gradebook.csv"
    proc = subprocess.Popen(
        [sys.executable, "-m", "safecbf", "grade", str(subs), "--out", str(book),
         "--autograder", str(out / "autograder"), "--jobs", "1"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
        start_new_session=True)
    first = proc.stdout.readline()
    assert first.startswith("[1/3] "), first
    os.killpg(proc.pid, signal.SIGINT)  # as a terminal's Ctrl-C reaches the whole group
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "interrupted: 1 of 3 submissions graded, saved to" in err and "\n" not in err.strip()
    assert not book.exists()
    partial = pd.read_csv(tmp_path / "gradebook.partial.csv", keep_default_na=False)
    assert len(partial) == 1 and partial["total"].iloc[0] == 5
    zip_path = out / "autograder" / "01_braking.zip"  # on every grader's command line
    left = subprocess.run(["pgrep", "-f", f"otter run .*{zip_path}"], capture_output=True,
                          text=True)
    assert left.stdout.strip() == "", "an otter run is still running"
