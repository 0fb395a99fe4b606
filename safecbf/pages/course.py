"""The course: graded assignments built from the classroom notebooks, and a local gradebook.

The notebooks in ``notebooks/`` are the teacher's: each graded question is written in
otter-grader's notebook format (raw cells ``# BEGIN QUESTION`` … ``# END QUESTION`` around
the prompt, the solution between ``# BEGIN SOLUTION`` and ``# END SOLUTION``, and its tests
between ``# BEGIN TESTS`` and ``# END TESTS``; a test cell is hidden when its config says
``hidden: true``). Two tags of ours mark what a student must not see:

``answer``
    a cell that answers a *Predict, then run* prompt (the prediction itself is graded in a
    question before it);
``report``
    a cell that only serves the reproduction report (records, ledger entries).

:func:`build_course` (``make course``, ``python -m safecbf course --out DIR``) runs
``otter assign`` on every notebook that has a question and writes

* ``student/NN_*.ipynb``: each solution replaced by a scaffold (``...`` where the student
  writes), a ``grader.check("qN")`` cell after it, the public tests, and no answer, hidden
  test, ``answer`` or ``report`` cell;
* ``autograder/NN_*.zip``: the tests, hidden ones included, for ``otter run`` and Gradescope
  (with this package's source and the pinned environment as its requirements);
* ``solutions/NN_*.ipynb``: the teacher's notebooks, every answer present.

:func:`grade` (``python -m safecbf grade SUBMISSIONS --out gradebook.csv``) runs
``otter run`` on every submitted notebook, one per core at a time, and writes one row per
student, one column per question and the totals. A notebook that fails to run gets zero for
what it did not reach and a message in its row; nothing crashes the gradebook.

:func:`for_edition` gives the cells a page of the report shows: the student's page has the
scaffolds and none of the above; the teacher's has everything but otter's markers.
"""

from __future__ import annotations

import contextlib
import copy
import functools
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import SafeCBFError
from ..files import private_directory, scratch_directory, swap_directory

__all__ = [
    "ANSWER_TAG", "COURSE_MARKER", "REPORT_TAG", "CourseError", "build_course",
    "check_lessons", "for_edition", "grade", "questions", "skippable", "warm",
    "with_mistakes",
]

ROOT = Path(__file__).resolve().parents[2]  # the repository: safecbf/pages/ is two below
NOTEBOOKS = ROOT / "notebooks"
ANSWER_TAG = "answer"
REPORT_TAG = "report"
#: The key of our own cell metadata: ``{"mistake": {"old": ..., "new": ...}}`` on a solution
#: cell plants a plausible mistake the hidden tests must catch (the course's tests use it);
#: it never reaches a student notebook.
META_KEY = "safecbf"
#: The file that marks a directory as a course safecbf wrote (and may therefore replace).
COURSE_MARKER = ".safecbf-course"
#: Seconds one submission may take under ``otter run`` before it is stopped and scored zero.
GRADE_TIMEOUT = 1800

_BOUNDARY = re.compile(r"^\s*#\s*(ASSIGNMENT CONFIG|(BEGIN|END)\s+(QUESTION|SOLUTION|TESTS|PROMPT))"
                       r"\b")
_TEST_CONFIG = re.compile(r'^\s*"""\s*#\s*BEGIN TEST CONFIG(.*?)"""\s*#\s*END TEST CONFIG\s*\n?',
                          re.S)
_SOLUTION_MARK = re.compile(r"\s*#\s*(BEGIN SOLUTION( NO PROMPT)?|END SOLUTION|SOLUTION"
                            r"( NO PROMPT)?|BEGIN PROMPT|END PROMPT)\s*$")


class CourseError(SafeCBFError, ValueError):
    """The course could not be built or graded: one line saying what and what to do."""


# --------------------------------------------------------------------------- the cells
def _tags(cell) -> list[str]:
    return list(cell.get("metadata", {}).get("tags", []))


def _boundary(cell) -> tuple[str, str] | None:
    """``("BEGIN", "QUESTION")`` for otter's raw boundary cells, ``None`` for any other."""
    if cell.cell_type != "raw":
        return None
    m = _BOUNDARY.match(cell.source)
    if m is None:
        return None
    if m.group(1) == "ASSIGNMENT CONFIG":
        return ("CONFIG", "ASSIGNMENT")
    return (m.group(2), m.group(3))


def roles(nb) -> list[str]:
    """Return each cell's role: boundary, prompt, solution, test, answer, report or plain.

    ``plain`` is a cell of the lesson that every edition shows.

    Raises
    ------
    CourseError
        If otter's boundaries are unbalanced or nested where they may not be.
    """
    out, stack = [], []
    for k, cell in enumerate(nb.cells, start=1):
        b = _boundary(cell)
        if b is not None:
            kind, what = b
            if kind == "BEGIN":
                if what in stack or (what != "QUESTION" and "QUESTION" not in stack):
                    raise CourseError(f"cell {k}: '# BEGIN {what}' inside another {what} or "
                                      "outside a question")
                stack.append(what)
            elif kind == "END":
                if not stack or stack[-1] != what:
                    raise CourseError(f"cell {k}: '# END {what}' without its '# BEGIN {what}'")
                stack.pop()
            out.append("boundary")
            continue
        tags = _tags(cell)
        if "SOLUTION" in stack:
            out.append("solution")
        elif "TESTS" in stack:
            out.append("test")
        elif ANSWER_TAG in tags:
            out.append("answer")
        elif REPORT_TAG in tags:
            out.append("report")
        elif "QUESTION" in stack:
            out.append("prompt")
        else:
            out.append("plain")
    if stack:
        raise CourseError(f"'# BEGIN {stack[-1]}' is never ended")
    return out


@dataclass
class Question:
    """One graded question of a notebook, as its tests define it."""

    name: str
    points: float
    public: int = 0
    hidden: int = 0
    solution_cells: list[int] = field(default_factory=list)


def questions(nb) -> list[Question]:
    """Return the graded questions of a notebook in order, with points and test counts.

    Raises
    ------
    CourseError
        If a question has no name, no solution, no test or two questions share a name.
    """
    import yaml

    found: list[Question] = []
    current = None
    for k, (cell, role) in enumerate(zip(nb.cells, roles(nb), strict=True)):
        b = _boundary(cell)
        if b == ("BEGIN", "QUESTION"):
            try:
                config = yaml.safe_load(cell.source.split("\n", 1)[1] if "\n" in cell.source
                                        else "") or {}
                points = config.get("points", 1)
                points = sum(points) if isinstance(points, list) else float(points)
            except (yaml.YAMLError, AttributeError, TypeError, ValueError) as exc:
                said = " ".join(str(exc).split())
                raise CourseError(f"cell {k + 1}: the question's config is not 'name: qN' "
                                  f"and 'points: P' lines ({said})") from None
            name = config.get("name")
            if not name:
                raise CourseError(f"cell {k + 1}: a question needs a 'name:'")
            if any(q.name == name for q in found):
                raise CourseError(f"cell {k + 1}: two questions are named {name!r}")
            current = Question(name, float(points))
            found.append(current)
        elif b == ("END", "QUESTION"):
            if not current.solution_cells or current.public + current.hidden == 0:
                raise CourseError(f"question {current.name}: needs a solution and a test")
            current = None
        elif role == "solution":
            current.solution_cells.append(k)
        elif role == "test":
            m = _TEST_CONFIG.match(cell.source)
            hidden = bool(m and (yaml.safe_load(m.group(1)) or {}).get("hidden"))
            if hidden:
                current.hidden += 1
            else:
                current.public += 1
    return found


def scaffold(source: str) -> str:
    """Return a solution cell as the student sees it: otter's own replacement."""
    from otter.assign.solutions import replace_solutions

    return "\n".join(replace_solutions(source.split("\n"), "python"))


def _unmarked(source: str) -> str:
    """Return a solution cell without otter's markers (teacher's page, solutions)."""
    lines = []
    for line in source.split("\n"):
        bare = _SOLUTION_MARK.sub("", line)
        if bare != line and not bare.strip():
            continue  # a line that was only a marker
        lines.append(bare)
    return "\n".join(lines)


def for_edition(nb, edition: str):
    """Return the cells a page shows: a copy of the executed ``nb`` for one edition.

    Parameters
    ----------
    nb : nbformat.NotebookNode
        The teacher's notebook (executed or not).
    edition : {"student", "teacher"}
        ``"student"``: each solution as its scaffold without outputs, and no test, answer
        or report cell. ``"teacher"``: every cell, the solutions without otter's markers.
        Otter's boundary cells are left out of both.

    Returns
    -------
    nbformat.NotebookNode
    """
    if edition not in ("student", "teacher"):
        raise CourseError(f"edition = {edition!r}, expected 'student' or 'teacher'")
    out = copy.deepcopy(nb)
    cells = []
    for cell, role in zip(out.cells, roles(nb), strict=True):
        if role == "boundary":
            continue
        if edition == "student":
            if role in ("test", "answer", "report"):
                continue
            if role == "solution":
                if cell.cell_type == "code":
                    cell.source, cell.outputs, cell.execution_count = \
                        scaffold(cell.source), [], None
                else:
                    cell.source = "_Type your answer here, replacing this text._"
        elif role == "solution" and cell.cell_type == "code":
            cell.source = _unmarked(cell.source)
        cells.append(cell)
    out.cells = cells
    return out


# --------------------------------------------------------------------------- dependencies
#: otter's tag for a cell its grading leaves out (the student still runs it in Jupyter).
IGNORE_TAG = "otter_ignore"
#: Calls whose effect is on the process rather than on a name (a seed, the import path,
#: matplotlib's settings, warnings): a cell making one is always run.
_PROCESS_CALLS = re.compile(r"(^|\.)(seed|chdir|setrecursionlimit|set_printoptions|"
                            r"filterwarnings|simplefilter)$|^(sys|os)\.|rcParams|"
                            r"^matplotlib\.use$")


class _Cell:
    """What a cell's code takes from outside (``used``), binds and changes.

    ``bound``: the names bound at the cell's top level (assignment, ``def``, ``class``,
    ``import``, loop and ``with`` targets, ``global``); names bound inside a function body
    are that function's. ``changed``: the names it changes in place (``d[k] = v``,
    ``obj.x = v``, ``obj.method(...)``). ``imports``: the names it imports. A name the cell
    both uses and binds counts as its own. ``always`` marks a cell whose effect no name
    shows: a star import, a ``global`` statement, a call of :data:`_PROCESS_CALLS`.
    ``python`` is False for a cell that is not plain Python (a magic).
    """

    def __init__(self, source: str):
        import ast

        self.used, self.bound, self.changed, self.imports = set(), set(), set(), set()
        self.stored: set[str] = set()  # the names assigned into: d[k] = v, obj.x = v
        self.always, self.python = False, True
        try:
            tree = ast.parse(source)
        except SyntaxError:
            self.python = False
            return

        def local_names(fn) -> set[str]:
            """Return a function's own names: its arguments and what its body binds."""
            args = fn.args
            names = {a.arg for a in (*args.posonlyargs, *args.args, *args.kwonlyargs)}
            names |= {a.arg for a in (args.vararg, args.kwarg) if a is not None}
            for node in ast.walk(fn):
                if isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
                    names.add(node.id)
            return names

        def visit(node, depth, scope=frozenset()):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef,
                                 ast.Lambda)):
                if depth == 0 and not isinstance(node, ast.Lambda):
                    self.bound.add(node.name)
                inner = scope | (local_names(node) if not isinstance(node, ast.ClassDef)
                                 else set())
                for child in ast.iter_child_nodes(node):
                    visit(child, depth + 1, inner)
                return
            if isinstance(node, ast.Name):
                if isinstance(node.ctx, ast.Load):
                    if node.id not in scope:
                        self.used.add(node.id)
                elif depth == 0:
                    self.bound.add(node.id)
            elif isinstance(node, (ast.Import, ast.ImportFrom)):
                for alias in node.names:
                    if alias.name == "*":
                        self.always = True
                    elif depth == 0:
                        self.imports.add((alias.asname or alias.name).split(".")[0])
            elif isinstance(node, ast.Global):
                self.always = True
                self.bound.update(node.names)
            elif isinstance(node, (ast.Subscript, ast.Attribute)) and isinstance(
                    node.ctx, ast.Store):
                base = _base(node)
                if base is not None:
                    self.changed.add(base)
                    self.stored.add(base)
            elif isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
                if _PROCESS_CALLS.search(_dotted(node.func)):
                    self.always = True
                base = _base(node.func)
                if base is not None:
                    self.changed.add(base)
            for child in ast.iter_child_nodes(node):
                visit(child, depth, scope)

        visit(tree, 0)
        self.bound |= self.imports
        self.used -= self.bound  # a name it binds itself is its own

    @property
    def defined(self) -> set[str]:
        """The names a later cell may take from this one: bound or changed here."""
        return self.bound | self.changed


def _base(node) -> str | None:
    import ast

    while isinstance(node, (ast.Subscript, ast.Attribute, ast.Call)):
        node = node.func if isinstance(node, ast.Call) else node.value
    return node.id if isinstance(node, ast.Name) else None


def _dotted(node) -> str:
    import ast

    parts = []
    while isinstance(node, ast.Attribute):
        parts.append(node.attr)
        node = node.value
    if isinstance(node, ast.Name):
        parts.append(node.id)
    return ".".join(reversed(parts))


def check_lessons(nb) -> None:
    """Refuse a lesson cell that uses what a solution defines.

    In the student's notebook that name is the student's (an unanswered ``...`` at first):
    the lesson cell would fail there, or carry the student's mistake as the lesson's.

    Raises
    ------
    CourseError
        Naming the cell, the name and the solution cell (counted from 1).
    """
    answered: dict[str, int] = {}  # name -> the solution cell that binds it
    lesson: set[str] = set()  # what the lesson itself has bound so far
    for k, (cell, role) in enumerate(zip(nb.cells, roles(nb), strict=True)):
        if cell.cell_type != "code":
            continue
        info = _Cell(cell.source)
        if role == "plain":
            clash = sorted(n for n in info.used if n in answered)
            if clash:
                raise CourseError(
                    f"cell {k + 1} uses {clash[0]!r}, the student's answer in cell "
                    f"{answered[clash[0]] + 1}: in the student's notebook it would fail or "
                    "carry the student's mistake; compute it in the cell itself or in the "
                    "question")
            for n in info.bound:
                answered.pop(n, None)
            lesson |= info.bound
        elif role == "solution":
            for n in info.bound:  # a module the lesson imported already stays the lesson's
                if not (n in info.imports and n in lesson):
                    answered[n] = k


_ANSWER_CELL_TAGS = ("otter_answer_cell", "otter_assign_solution_cell")


def skippable(nb, test_names) -> set[int]:
    """Return the cells of a submission whose run no grade depends on.

    Grading needs the answer cells (otter's tags), otter's own cells (its initialisation
    and the ``grader.check`` calls) and, transitively, every earlier cell that defines or
    changes a name they or the tests use, or that acts on the process or assigns into
    something imported (:class:`_Cell`), and every cell before a magic; any other code
    cell (a figure, a slider, a long run) can be left out of ``otter run``
    (:data:`IGNORE_TAG`). The plan is made on the submission itself, so a cell of the
    lesson the student's answer uses is run, and so is a cell the student added or changed
    that such an answer needs.

    Parameters
    ----------
    nb : nbformat.NotebookNode
        The submitted notebook.
    test_names : set of str
        The names the question's tests use.
    """
    cells = [(_Cell(c.source) if c.cell_type == "code" else None) for c in nb.cells]
    last_magic = max((k for k, c in enumerate(cells) if c is not None and not c.python),
                     default=-1)
    imported = set().union(*(c.imports for c in cells if c is not None))
    needed = set(test_names)
    keep = set(range(last_magic + 1))  # nothing before a magic is left out
    for k in range(len(nb.cells) - 1, -1, -1):
        info, cell = cells[k], nb.cells[k]
        if info is None:
            continue
        tags = set(cell.metadata.get("tags", []))
        own = bool(tags & set(_ANSWER_CELL_TAGS)) or "grader.check(" in cell.source \
            or "import otter" in cell.source
        into_module = info.stored & imported  # a registry's entry, a module's setting
        gives = info.bound | (info.changed - imported)  # np.linspace(...) changes no np
        if own or info.always or into_module or k in keep or gives & needed:
            keep.add(k)
            needed |= info.used
    return {k for k, info in enumerate(cells) if info is not None and k not in keep}


@functools.lru_cache(maxsize=64)
def _test_names(zip_path: Path) -> frozenset[str]:
    """Every name an autograder's tests use (their doctest lines, parsed)."""
    import ast
    import zipfile

    names: set[str] = set()
    with zipfile.ZipFile(zip_path) as z:
        for name in z.namelist():
            if not (name.startswith("tests/") and name.endswith(".py")):
                continue
            for node in ast.parse(z.read(name).decode()).body:
                if isinstance(node, ast.Assign) and any(
                        getattr(t, "id", None) == "test" for t in node.targets):
                    for suite in ast.literal_eval(node.value).get("suites", []):
                        for case in suite.get("cases", []):
                            code = "\n".join(line[4:] for line in case["code"].splitlines()
                                             if line.startswith((">>> ", "... ")))
                            names |= _Cell(code).used  # what a test takes from the notebook
    return names


# --------------------------------------------------------------------------- assign
def assignment_config(stem: str, package: str | None) -> str:
    """Return the ``# ASSIGNMENT CONFIG`` cell for notebook ``stem`` (one for all)."""
    lines = ["# ASSIGNMENT CONFIG", f"name: {stem}", "run_tests: false", "solutions_pdf: false",
             "export_cell: false", "check_all_cell: false", "init_cell: true",
             "generate: true"]
    if package is not None:
        # Gradescope unpacks the zip into /autograder/source and installs requirements.txt:
        # the pinned environment, then this package from the source shipped beside it.
        # the Python the pins are for (otter's image would use its own default)
        lines += [f"python_version: \"{sys.version_info.major}.{sys.version_info.minor}\"",
                  "requirements: requirements.txt", "overwrite_requirements: false",
                  "files:", f"  - {package}"]
    return "\n".join(lines) + "\n"


def _read_all(notebooks: list[Path]) -> list[tuple[Path, object, int]]:
    """``(path, notebook, number of graded questions)`` for each notebook, checked."""
    import nbformat

    out = []
    for path in notebooks:
        try:
            nb = nbformat.read(path, as_version=4)
        except Exception as exc:
            said = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
            raise CourseError(f"notebook {path}: cannot be read ({said})") from None
        try:
            n = len(questions(nb))
        except CourseError as exc:
            raise CourseError(f"notebook {path.name}: {exc}") from None
        out.append((path, nb, n))
    return out


#: How the teacher's notebooks link the mathematics (JupyterLab opens it from the
#: repository), and how a course's notebooks do: a copy of it sits beside them.
MATHEMATICS_LINK = "../reports/mathematics.md"


def _self_contained(nb) -> None:
    """Point a notebook's links to the mathematics at the copy beside it."""
    for c in nb.cells:
        if c.cell_type == "markdown":
            c.source = c.source.replace(f"]({MATHEMATICS_LINK}", "](mathematics.md")


def _requirements(package: str) -> str:
    pins = [line for line in (ROOT / "environment.txt").read_text().splitlines()
            if line and not line.startswith(("#", "-e"))]
    return "\n".join(pins + [f"/autograder/source/files/{package}"]) + "\n"


def _sdist(into: Path) -> Path:
    """Pack this package's source (an sdist pip can install) for the autograder zips."""
    import tarfile

    from ..version import __version__

    name = f"safecbf-{__version__}"
    path = into / f"{name}.tar.gz"
    members = [ROOT / "pyproject.toml", ROOT / "README.md",
               *sorted((ROOT / "safecbf").rglob("*.py"))]  # every layer
    with tarfile.open(path, "w:gz") as tar:
        for f in members:
            tar.add(f, arcname=f"{name}/{f.relative_to(ROOT)}")
    return path


def _student_cleaned(nb):
    """Remove the ``answer`` and ``report`` cells, our metadata and every output."""
    nb.cells = [c for c in nb.cells if not {ANSWER_TAG, REPORT_TAG} & set(_tags(c))]
    for c in nb.cells:
        c.metadata.pop(META_KEY, None)  # a planted mistake would give the answer away
        if c.cell_type == "code":
            c.outputs, c.execution_count = [], None
    _self_contained(nb)
    return nb


def _solutions_cleaned(nb):
    """Otter's solutions notebook without otter's markers: every answer, no output."""
    nb.cells = [c for c in nb.cells if _boundary(c) is None]
    for c in nb.cells:
        if c.cell_type == "code":
            c.source = _unmarked(c.source)
            c.outputs, c.execution_count = [], None
    _self_contained(nb)
    return nb


def _write_notebook(nb, path: Path) -> None:
    import nbformat

    tmp = path.with_name(f".{path.name}.tmp")
    nbformat.write(nb, tmp)
    os.replace(tmp, path)


def _otter_assign(master: Path, result: Path) -> None:
    """Run ``otter assign`` quietly; its own output only when it fails."""
    proc = subprocess.run([sys.executable, "-m", "otter", "assign", "--no-run-tests",
                           "--no-pdfs", str(master), str(result)],
                          capture_output=True, text=True, cwd=master.parent)
    if proc.returncode != 0:
        tail = (proc.stderr.strip() or proc.stdout.strip()).splitlines()
        raise CourseError(f"otter assign failed on {master.name}: "
                          f"{tail[-1] if tail else 'no message'}")


def build_course(out="course", notebooks: list[Path] | None = None, jobs: int | None = None,
                 progress=print) -> Path:
    """Write the course: student notebooks, autograder zips and solutions, into ``out``.

    Parameters
    ----------
    out : str or Path
        Target directory: new, empty, or a course written earlier whose files are all as
        written (a foreign or changed file, a student's saved work say, is refused and named;
        nothing is emptied); replaced only when the whole build succeeds.
    notebooks : list of Path, optional
        The teacher's notebooks (default: every ``notebooks/*.ipynb``); one without a
        graded question is copied into ``student/`` and ``solutions/`` as a lesson
        (without ``answer`` and ``report`` cells in ``student/``), so that links between
        the notebooks work there; each edition has a copy of the mathematics page beside it.
    jobs : int, optional
        ``otter assign`` processes at once (default: one per core).
    progress : callable, optional
        Receives one line per notebook written.

    Returns
    -------
    Path
        ``out``, holding ``student/``, ``autograder/`` and ``solutions/``.

    Raises
    ------
    CourseError
        If ``out`` is refused, a notebook's questions are malformed, or otter fails.
    """
    out = Path(out).resolve()
    notebooks = sorted(NOTEBOOKS.glob("*.ipynb")) if notebooks is None else \
        [Path(p) for p in notebooks]
    found = _read_all(notebooks)
    if not any(n for _, _, n in found):
        raise CourseError("no notebook has a graded question ('# BEGIN QUESTION')")
    _check_course_target(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = private_directory(out.parent, f"{out.name}.tmp-")  # a killed build's go first
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o777 & ~umask)  # mkdtemp makes it private; a course is for the class
    try:
        work = tmp / ".work"
        for sub in ("student", "autograder", "solutions", ".work"):
            (tmp / sub).mkdir()
        package = _sdist(work)
        (work / "requirements.txt").write_text(_requirements(package.name))

        def assign(item):
            import nbformat

            path, nb, n = item
            if n == 0:  # a lesson without graded questions: the same in both editions
                _write_notebook(_student_cleaned(copy.deepcopy(nb)), tmp / "student" / path.name)
                _write_notebook(_solutions_cleaned(copy.deepcopy(nb)),
                                tmp / "solutions" / path.name)
                return path, n
            check_lessons(nb)
            master = copy.deepcopy(nb)
            master.cells.insert(0, nbformat.v4.new_raw_cell(
                assignment_config(path.stem, package.name)))
            mdir = work / path.stem
            mdir.mkdir()
            shutil.copy(package, mdir / package.name)
            shutil.copy(work / "requirements.txt", mdir / "requirements.txt")
            nbformat.write(master, mdir / path.name)
            _otter_assign(mdir / path.name, mdir / "dist")
            dist = mdir / "dist"
            for edition, clean in (("student", _student_cleaned),
                                   ("solutions", _solutions_cleaned)):
                made = dist / ("student" if edition == "student" else "autograder") / path.name
                _write_notebook(clean(nbformat.read(made, as_version=4)),
                                tmp / edition / path.name)
            zips = sorted((dist / "autograder").glob("*.zip"))
            shutil.move(zips[-1], tmp / "autograder" / f"{path.stem}.zip")
            return path, n

        with ThreadPoolExecutor(max_workers=jobs or os.cpu_count() or 1) as pool:
            futures = [pool.submit(assign, item) for item in found]
            for k, future in enumerate(as_completed(futures), start=1):
                path, n = future.result()
                what = f"{n} graded questions" if n else "a lesson, no graded question"
                progress(f"[{k}/{len(found)}] {path.stem}: {what}")
        shutil.rmtree(work)
        for edition in ("student", "solutions"):
            shutil.copy(ROOT / "reports" / "mathematics.md", tmp / edition / "mathematics.md")
        _write_marker(tmp)
        _check_course_target(out)  # again: a student may have saved a notebook meanwhile
        swap_directory(tmp, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    progress(f"course: {out} (student/, autograder/, solutions/)")
    return out


def _digest(path: Path) -> str:
    import hashlib

    return hashlib.sha256(path.read_bytes()).hexdigest()


def _write_marker(directory: Path) -> None:
    """List every file of a finished course with its checksum, in the course's marker."""
    import json

    files = {str(p.relative_to(directory)): _digest(p)
             for p in sorted(directory.rglob("*")) if p.is_file()}
    (directory / COURSE_MARKER).write_text(json.dumps(
        {"written_by": "safecbf course: 'python -m safecbf course' may replace this directory "
                       "while every file in it is as listed here", "files": files},
        indent=1) + "\n")


def _check_course_target(out: Path) -> None:
    """Refuse a target unless it is new, empty, or a course whose files are all as written.

    Students work in ``course/student`` (``make lab``): a notebook saved there since the
    course was built is theirs, so the course is not replaced; the message names it.
    """
    import json

    if out.exists() and not out.is_dir():
        raise CourseError(f"--out {out} is a file, not a directory; choose a new directory, "
                          "an empty one or an earlier course")
    if not out.is_dir() or not any(out.iterdir()):
        return
    try:
        listed = json.loads((out / COURSE_MARKER).read_text())["files"]
    except (OSError, ValueError, KeyError, TypeError):
        first = sorted(p.name for p in out.iterdir())[0]
        raise CourseError(f"--out {out} holds files that safecbf did not write ({first}); "
                          "nothing was touched. Choose a new or empty directory, or an "
                          "earlier course") from None
    changed, foreign = [], []
    for p in sorted(out.rglob("*")):
        rel = p.relative_to(out).as_posix()
        if rel == COURSE_MARKER or (p.is_dir() and any(p.iterdir())):
            continue
        if rel not in listed:
            foreign.append(rel + ("/" if p.is_dir() else ""))
        elif _digest(p) != listed[rel]:
            changed.append(rel)
    if changed or foreign:
        def listed_(names):
            names = sorted(names, key=lambda r: (not r.endswith(".ipynb"), r))
            return ", ".join(names[:4]) + (f" and {len(names) - 4} more"
                                           if len(names) > 4 else "")

        parts = ([f"changed since safecbf wrote them: {listed_(changed)}"] if changed else [])
        parts += ([f"not written by safecbf: {listed_(foreign)} (Jupyter's checkpoints, "
                   "otter's .OTTER_LOG, or yours)"] if foreign else [])
        raise CourseError(f"--out {out}: {'; '.join(parts)}; nothing was touched. Move them "
                          "(a student's work?), or choose another --out")


# --------------------------------------------------------------------------- grade
@dataclass
class Graded:
    """One submission's scores: question -> (score, max), and what went wrong, if anything."""

    student: str
    assignment: str
    scores: dict = field(default_factory=dict)
    message: str = ""
    path: Path | None = None


def _assignment_of(path: Path) -> str:
    import json

    try:
        meta = json.loads(path.read_text(encoding="utf-8")).get("metadata", {})
        name = meta.get("otter", {}).get("assignment_name")
    except (OSError, ValueError, AttributeError):
        name = None
    return name or path.stem


def _submissions(root: Path) -> list[tuple[str, Path]]:
    """``(student, notebook)`` pairs: ``root/STUDENT/NN_*.ipynb`` or ``root/STUDENT.ipynb``.

    The student is the folder that holds the notebook, as a path below ``root``
    (``section1/dan``), or the notebook's name when it lies in ``root`` itself.
    """
    found = []
    for path in sorted(root.rglob("*.ipynb")):
        rel = path.relative_to(root)
        if any(part.startswith(".") for part in rel.parts):
            continue  # checkpoints and hidden folders
        student = rel.parent.as_posix() if len(rel.parts) > 1 else path.stem
        found.append((student, path))
    return found


#: otter's own cells in a submission: an error there is otter's, not the student's.
_OTTER_CELL = re.compile(r"import otter|grader\.check\(")


def _error_in(nb) -> str:
    """Return the first error a graded notebook raised, as one line (``""`` if none)."""
    for cell in getattr(nb, "cells", []) or []:
        if _OTTER_CELL.search(cell.get("source", "")):
            continue
        for o in cell.get("outputs", []) if cell.get("cell_type") == "code" else []:
            if o.get("output_type") == "error":
                first = (cell.get("source", "").strip().splitlines() or [""])[0][:40]
                return (f"the cell starting {first!r} raised {o.get('ename')}: "
                        f"{o.get('evalue', '')}").strip()
    return ""


class _Graders:
    """The ``otter run`` processes running now, so that Ctrl-C can stop every one.

    Each runs in a session of its own (a kernel it starts dies with its group), so the
    terminal's Ctrl-C does not reach it: :meth:`stop` kills the groups.
    """

    def __init__(self):
        import threading

        self._lock, self._procs, self.stopped = threading.Lock(), set(), False

    def run(self, argv, cwd, timeout):
        with self._lock:
            if self.stopped:
                raise KeyboardInterrupt
            env = dict(os.environ, TMPDIR=str(cwd))  # otter's own temporary files: ours
            proc = subprocess.Popen(argv, cwd=cwd, stdout=subprocess.PIPE, env=env,
                                    stderr=subprocess.PIPE, text=True, start_new_session=True)
            self._procs.add(proc)
        try:
            out, err = proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self._kill(proc)
            proc.communicate()
            raise
        finally:
            with self._lock:
                self._procs.discard(proc)
        if self.stopped:
            raise KeyboardInterrupt
        return proc.returncode, out, err

    @staticmethod
    def _kill(proc) -> None:
        import signal

        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, signal.SIGKILL)

    def stop(self) -> None:
        with self._lock:
            self.stopped = True
            for proc in list(self._procs):
                self._kill(proc)


def _for_grading(path: Path, target: Path, zip_path: Path) -> None:
    """Copy a submission for ``otter run``, its cells no grade depends on tagged to skip."""
    import nbformat

    try:
        nb = nbformat.read(path, as_version=4)
    except Exception:  # not a notebook: otter says so, in the row's message
        shutil.copy(path, target)
        return
    for k in skippable(nb, _test_names(zip_path)):
        tags = nb.cells[k].metadata.setdefault("tags", [])
        if IGNORE_TAG not in tags:
            tags.append(IGNORE_TAG)
    nbformat.write(nb, target)


def _grade_one(student: str, path: Path, zips: dict, timeout: float,
               graders: _Graders) -> Graded:
    import json

    assignment = _assignment_of(path)
    row = Graded(student, assignment, path=path)
    zip_path = zips.get(assignment)
    if zip_path is None:
        row.message = (f"{path.name}: no autograder for assignment {assignment!r} "
                       f"(have {', '.join(sorted(zips))})")
        return row
    with scratch_directory("safecbf-grade-") as d:  # a killed grading's go first
        work = Path(d)
        # Under the assignment's own name (otter's first cell opens it by that name, so a
        # renamed copy grades as well), with the cells no grade needs marked for otter.
        submitted = work / f"{assignment}.ipynb"
        _for_grading(path, submitted, zip_path)
        results = work / "results"
        results.mkdir()
        try:
            code, out, err = graders.run(
                [sys.executable, "-m", "otter", "run", "--no-logo", "-p", "-a", str(zip_path),
                 "-o", str(results), str(submitted)], work, timeout)
        except subprocess.TimeoutExpired:
            row.message = f"{path.name}: stopped after {timeout:g} s; scored zero"
            return row
        rfile = results / "results.json"
        if code != 0 or not rfile.exists():
            tail = (err.strip() or out.strip()).splitlines()
            row.message = (f"{path.name}: could not be graded ("
                           f"{tail[-1] if tail else 'otter run wrote no results'}); "
                           "scored zero")
            return row
        data = json.loads(rfile.read_text())
        unscored = []
        for t in data.get("tests", []):
            if t.get("name") == "Public Tests":
                continue
            if t.get("max_score") is None:  # "Autograder Failed", ...: otter's, not a 0
                unscored.append(str(t.get("name")))
                continue
            row.scores[t["name"]] = (float(t.get("score") or 0.0), float(t["max_score"]))
        if unscored or not row.scores:
            row.message = (f"{path.name}: otter reported {', '.join(unscored) or 'no score'}"
                           "; scored zero")
            return row
        pkl = work / "results.pkl"  # otter run -p writes it where it runs, with dill
        if pkl.exists():
            with contextlib.suppress(Exception):
                import dill

                with open(pkl, "rb") as f:
                    error = _error_in(getattr(dill.load(f), "notebook", None))
                if error:
                    row.message = f"{path.name}: {error}"
    return row


def grade(submissions, out="gradebook.csv", autograder="course/autograder",
          jobs: int | None = None, timeout: float = GRADE_TIMEOUT, progress=print):
    """Grade every submitted notebook with ``otter run`` and write the gradebook.

    Parameters
    ----------
    submissions : str or Path
        A directory: one folder per student holding the notebooks as assigned
        (``alice/03_constraint_families.ipynb``), or one notebook per student
        (``alice.ipynb``). The assignment is read from the notebook (otter's metadata), else
        from its file name.
    out : str or Path
        The gradebook CSV; written atomically, and never over a file that is not a gradebook
        this function wrote unless it is one (its first column is ``student``).
    autograder : str or Path
        The directory of autograder zips :func:`build_course` wrote.
    jobs : int, optional
        Submissions graded at once (default: one per core).
    timeout : float
        Seconds one submission may take.
    progress : callable, optional
        Receives one line per graded submission.

    Returns
    -------
    pandas.DataFrame
        One row per student: ``ASSIGNMENT:qN`` scores, ``ASSIGNMENT:total``, ``total``,
        ``max``, and ``messages``.
    """
    root, out, autograder = Path(submissions), Path(out), Path(autograder)
    if not root.is_dir():
        raise CourseError(f"submissions {root}: no such directory")
    zips = {p.stem: p.resolve() for p in sorted(autograder.glob("*.zip"))}
    if not zips:
        raise CourseError(f"autograder {autograder}: no autograder zip there; run "
                          "'python -m safecbf course' first")
    found = _submissions(root)
    if not found:
        raise CourseError(f"submissions {root}: no notebook there")
    _check_gradebook(out)
    start = time.perf_counter()
    rows: list[Graded] = []
    graders = _Graders()
    pool = ThreadPoolExecutor(max_workers=jobs or os.cpu_count() or 1)
    try:
        futures = {pool.submit(_grade_one, s, p, zips, timeout, graders): (s, p)
                   for s, p in found}
        for k, future in enumerate(as_completed(futures), start=1):
            student, path = futures[future]
            try:
                row = future.result()
            except KeyboardInterrupt:
                raise
            except Exception as exc:  # a grader failure is a row's message, never a crash
                row = Graded(student, _assignment_of(path),
                             message=f"{path.name}: {type(exc).__name__}: {exc}")
            rows.append(row)
            got = sum(s for s, _ in row.scores.values())
            most = sum(m for _, m in row.scores.values())
            progress(f"[{k}/{len(found)}] {student} {path.name}: {got:g}/{most:g}"
                     + (f" ({row.message})" if row.message else "")
                     + f"  {time.perf_counter() - start:.0f} s")
    except BaseException as exc:  # Ctrl-C, SIGTERM, a broken pipe: stop every grader
        pool.shutdown(wait=False, cancel_futures=True)
        graders.stop()
        pool.shutdown(wait=True)
        if isinstance(exc, KeyboardInterrupt):
            _keep_partial(rows, zips, out, len(found))
        raise
    pool.shutdown(wait=True)
    table = _gradebook(rows, zips)
    try:
        _check_gradebook(out)  # again: the grading took a while, and the place may change
        _write_csv_atomically(table, out)
    except (CourseError, OSError) as exc:
        rescue = Path(tempfile.gettempdir()) / f"{out.stem}.unsaved-{os.getpid()}.csv"
        _write_csv_atomically(table, rescue)
        raise CourseError(f"{exc}; the gradebook was saved to {rescue}") from None
    return table


def _keep_partial(rows: list, zips: dict, out: Path, total: int) -> None:
    """On Ctrl-C, write the submissions graded so far beside ``out`` (never over another's)."""
    import sys as _sys

    if not rows:
        print(f"interrupted: no submission was graded; {out} not written", file=_sys.stderr)
        return
    partial = out.with_name(f"{out.stem}.partial{out.suffix or '.csv'}")
    try:
        _check_gradebook(partial)
        _write_csv_atomically(_gradebook(rows, zips), partial)
    except (CourseError, OSError) as exc:
        print(f"interrupted: {len(rows)} of {total} submissions graded, not saved ({exc})",
              file=_sys.stderr)
        return
    print(f"interrupted: {len(rows)} of {total} submissions graded, saved to {partial}; "
          f"{out} not written", file=_sys.stderr)


def _max_points(zip_path: Path) -> dict:
    """Question -> points, read from an autograder zip's test files.

    A question's points are its ``points`` (a number, or a list summed); without them, the
    sum of its cases' points, else one point a case (as otter scores it).
    """
    import ast
    import zipfile

    points = {}
    with zipfile.ZipFile(zip_path) as z:
        for name in sorted(z.namelist()):
            if not (name.startswith("tests/") and name.endswith(".py")):
                continue
            for node in ast.parse(z.read(name).decode()).body:
                if isinstance(node, ast.Assign) and any(
                        getattr(t, "id", None) == "test" for t in node.targets):
                    test = ast.literal_eval(node.value)
                    total = test.get("points")
                    if isinstance(total, (list, tuple)):
                        total = sum(float(x) for x in total)
                    if total is None:
                        cases = [c for suite in test.get("suites", [])
                                 for c in suite.get("cases", [])]
                        given = [c.get("points") for c in cases if c.get("points")]
                        total = sum(given) if given else len(cases)
                    points[test["name"]] = float(total)
    return points


def _natural(name: str):
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name)]


def _chosen(rows: list[Graded]) -> tuple[Graded, str]:
    """One row for a student's assignment submitted in several notebooks, and why."""
    if len(rows) == 1:
        return rows[0], ""

    def rank(r):
        named = r.path is not None and r.path.stem == r.assignment
        mtime = r.path.stat().st_mtime if r.path is not None and r.path.exists() else 0.0
        return (named, mtime)

    best = max(rows, key=rank)
    others = ", ".join(sorted(r.path.name for r in rows if r is not best))
    return best, (f"{rows[0].assignment}: graded {best.path.name} (named as assigned, else "
                  f"the newest); also submitted {others}, not counted")


def _gradebook(rows: list[Graded], zips: dict):
    """One row per student, one column per question (in the assignments' order), totals."""
    import pandas as pd

    students = sorted({r.student for r in rows})
    assignments = sorted({r.assignment for r in rows if r.assignment in zips})
    maxima = {a: _max_points(zips[a]) for a in assignments}
    records = []
    for student in students:
        mine = [r for r in rows if r.student == student]
        rec = {"student": student}
        total = most = 0.0
        messages = []
        for a in assignments:
            subs = sorted((r for r in mine if r.assignment == a),
                          key=lambda r: str(r.path))
            r, why = _chosen(subs) if subs else (None, "")
            if why:
                messages.append(why)
            sub = 0.0
            for q in sorted(maxima[a], key=_natural):
                m = maxima[a][q]
                if r is not None:
                    score = r.scores.get(q, (0.0, m))[0]
                    sub += score
                rec[f"{a}:{q}"] = round(score, 5) if r is not None else float("nan")
                most += m
            rec[f"{a}:total"] = round(sub, 5) if r is not None else float("nan")
            total += sub
            if r is not None and r.message:
                messages.append(r.message)
        for r in sorted(mine, key=lambda r: str(r.path)):
            if r.assignment not in zips and r.message:
                messages.append(r.message)
        rec.update(total=round(total, 5), max=round(most, 5), messages="; ".join(messages))
        records.append(rec)
    return pd.DataFrame.from_records(records)


def _check_gradebook(out: Path) -> None:
    """Refuse to write over a file that is not a gradebook; check the place is writable."""
    if out.exists():
        if out.is_dir():
            raise CourseError(f"--out {out} is a directory; give the gradebook's file name")
        with open(out, encoding="utf-8", errors="replace") as f:
            first = f.readline().rstrip("\r\n")
        if not (first.startswith("student,") and first.endswith(",total,max,messages")):
            raise CourseError(f"--out {out} exists and is not a gradebook safecbf wrote; "
                              "nothing was touched. Choose another name or remove it")
    parent = out.resolve().parent
    if not parent.is_dir():
        raise CourseError(f"--out {out}: directory {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise CourseError(f"--out {out}: cannot write in {parent}")


def _write_csv_atomically(table, out: Path) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.resolve().parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as f:
            table.to_csv(f, index=False)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes it private; a gradebook is shared
        os.replace(tmp, out)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


# --------------------------------------------------------------------------- warm
def warm(controllers=None, progress=print) -> dict:
    """Compile the exact solver's run of every controller into the disk cache.

    A classroom's first cells would otherwise each wait 20-40 s for Numba, once per
    controller and machine; ``make lab`` and ``python -m safecbf warm`` (for a JupyterHub
    image) run this first. A controller already in the cache loads in about a second.

    Parameters
    ----------
    controllers : list of str, optional
        Default: every registered controller (``safecbf.control.rows.CONTROLLERS``), then
        the plane's (``safecbf.control.plane_step.PLANE_CONTROLLERS``, as ``"plane qp2"``).
    progress : callable, optional
        Receives one line per controller.

    Returns
    -------
    dict
        Controller -> seconds it took.
    """
    from ..control.codegen import cache_dir
    from ..control.plane_step import PLANE_CONTROLLERS
    from ..control.rows import CONTROLLERS
    from ..model.disturbances import outward
    from ..model.plane_scenarios import obstacle_field
    from ..model.scenarios import paper
    from ..run.driver import simulate
    from ..run.plane import simulate_plane

    names = list(CONTROLLERS) if controllers is None else list(controllers)
    planes = list(PLANE_CONTROLLERS) if controllers is None else []
    base = paper("fig3")
    windy = base.replace(true_mass=None, dt=1e-2)
    windy = windy.replace(disturbance=outward(windy))
    field = obstacle_field(4, dt=1e-2)
    seconds = {}
    total = len(names) + len(planes)
    progress(f"compiling {total} controllers into {cache_dir()} (20-40 s each the first "
             "time, about a second once cached)")
    for k, name in enumerate(names + [f"plane {p}" for p in planes], start=1):
        start = time.perf_counter()
        if name.startswith("plane "):  # the team in the plane (notebook 09)
            simulate_plane(field, name.split()[1], steps=3)
        else:
            res = simulate(base, name, steps=3, progress=False)
            _ = res.row_margins  # the rows recomputed from the states: compiled too
            simulate(windy, name, steps=3, progress=False)  # a drift that drives the plant
        seconds[name] = time.perf_counter() - start
        progress(f"[{k}/{total}] {name}: ready ({seconds[name]:.1f} s)")
    return seconds


# --------------------------------------------------------------------------- checking a course
def with_mistakes(nb, names=None):
    """Return a copy of a solutions notebook with planted mistakes applied.

    Each solution cell whose metadata holds ``{"safecbf": {"mistake": {"old", "new"}}}`` gets
    ``old`` replaced by ``new``: the plausible mistake its question's hidden test must catch.
    A teacher checks a question's tests with it, and the course's tests check every one.

    Parameters
    ----------
    nb : nbformat.NotebookNode
        A notebook of ``solutions/`` (or the teacher's).
    names : iterable of str, optional
        The questions whose mistakes to plant (default: every question's).

    Returns
    -------
    nbformat.NotebookNode

    Raises
    ------
    CourseError
        If a mistake's ``old`` text is not exactly once in its cell, or a named question has
        no planted mistake.
    """
    out = copy.deepcopy(nb)
    wanted = None if names is None else set(names)
    planted = set()
    for k, cell in enumerate(out.cells, start=1):
        m = cell.metadata.get(META_KEY, {}).get("mistake")
        if m is None:
            continue
        owner = _question_of(out.cells, k - 1)
        if wanted is not None and owner not in wanted:
            continue
        count = cell.source.count(m["old"])
        if count != 1:
            raise CourseError(f"cell {k}: the planted mistake's old text {m['old']!r} occurs "
                              f"{count} times, expected once")
        cell.source = cell.source.replace(m["old"], m["new"])
        planted.add(owner)
    if wanted is not None and wanted - planted:
        raise CourseError(f"no planted mistake for question(s) {sorted(wanted - planted)}")
    return out


def _question_of(cells, index: int) -> str | None:
    """Return the question of a cell: the next ``grader.check`` after it, or its block's."""
    import yaml

    for cell in cells[index:]:
        g = re.fullmatch(r'\s*grader\.check\("(\w+)"\)\s*', cell.source)
        if g:
            return g.group(1)
        if _boundary(cell) == ("END", "QUESTION"):
            break
    for cell in reversed(cells[:index]):
        if _boundary(cell) == ("BEGIN", "QUESTION"):
            return (yaml.safe_load(cell.source.split("\n", 1)[1]) or {}).get("name")
    return None


@contextlib.contextmanager
def refusing(module, *names, unless=None):
    """Make ``module.NAME`` raise while a student's function runs, in a hidden test.

    A question that asks the student to compute a row, a bound or a problem themselves
    checks with it that the answer does not just call the library's own function (which the
    test then compares it with). ``unless(*args, **kwargs)`` lets a call through (say,
    ``cvxpy_problem`` for another controller, which a solution may use for its local
    information). A name imported before (``from safecbf.constraints import f``) is not
    refused: the check catches the one-line call through the module, not every route.

    Parameters
    ----------
    module : module
        Where the refused functions are looked up (``safecbf.constraints``, ``safecbf``).
    *names : str
        The functions refused.
    unless : callable, optional
        A call for which it returns true goes through.
    """
    saved = {name: getattr(module, name) for name in names}

    def refused(name, real):
        def call(*args, **kwargs):
            if unless is not None and unless(*args, **kwargs):
                return real(*args, **kwargs)
            raise AssertionError(f"{module.__name__}.{name} was called: the question asks "
                                 "you to compute it yourself")
        return call

    for name, real in saved.items():
        setattr(module, name, refused(name, real))
    try:
        yield
    finally:
        for name, real in saved.items():
            setattr(module, name, real)
