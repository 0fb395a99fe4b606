# safecbf: every target creates .venv from environment.txt when it is missing or stale.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
export MPLBACKEND := Agg

.PHONY: venv test check lint report report-teacher course lab lab-teacher warm bench freeze clean

venv: $(VENV)/.installed

$(VENV)/.installed: environment.txt pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r environment.txt
	$(PY) -m ipykernel install --sys-prefix --name python3 >/dev/null
	touch $@

lint: venv
	$(VENV)/bin/ruff check safecbf tests

test: lint
	$(PY) -m pytest

# The edit-test loop: ruff and the library's tests, without the pages' tests (notebooks,
# report, course, browser) or the slow ones (long runs, fresh processes, worker pools); about
# two minutes once the kernels are compiled. make test runs everything.
PAGES_TESTS := tests/test_notebooks.py tests/test_report.py tests/test_site.py \
               tests/test_course.py tests/test_classroom.py
check: lint
	$(PY) -m pytest -q -m "not slow" $(addprefix --ignore=,$(PAGES_TESTS))

report: venv
	@$(PY) -m safecbf report

# The same report with the exercises' answers shown, in its own directory.
report-teacher: venv
	@$(PY) -m safecbf report --teacher --out reports/build-teacher

# The graded assignments: course/student (what students open), course/autograder (zips for
# otter run and Gradescope), course/solutions (the teacher's).
course: venv
	@$(PY) -m safecbf course --out course

# Every controller the notebooks use compiled into the disk cache (20-40 s each, once per
# machine), so that no first cell waits; a JupyterHub image build runs this too.
warm: venv
	@$(PY) -m safecbf warm

# The student notebooks in JupyterLab, with the project's kernel (the one in .venv), after
# compiling every controller; the course is built first if it is missing.
lab: venv warm
	@test -f course/.safecbf-course || $(PY) -m safecbf course --out course
	$(VENV)/bin/jupyter lab course/student

# The teacher's notebooks (every answer, the report's cells) in JupyterLab.
lab-teacher: venv warm
	$(VENV)/bin/jupyter lab notebooks

# BENCH_ARGS=--long runs the issue's full targets (N = 10^5 x 10^4 steps, 1000-scenario sweep).
bench: venv
	$(PY) -m safecbf.bench $(BENCH_ARGS)

# Re-pin environment.txt from what the venv holds now (after deliberate upgrades).
freeze: venv
	$(PY) -m pip freeze --exclude-editable | grep -v '^pip==' > .freeze.tmp
	{ sed -n '/^#/p' environment.txt; cat .freeze.tmp; echo "-e ."; } > environment.txt
	rm -f .freeze.tmp

clean:
	rm -rf reports/build reports/build-teacher .pytest_cache
