import os

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")

from safecbf.control.rows import CONTROLLERS, Controller  # noqa: E402
from safecbf.model import constraints as C  # noqa: E402
from safecbf.model.scenarios import paper  # noqa: E402


@pytest.fixture(scope="session")
def fig3():
    return paper("fig3")


@pytest.fixture(scope="session")
def built_report(tmp_path_factory):
    """One report build for the whole session: its index and every executed notebook.

    The notebook tests check the notebooks of this build (each ran once, as Jupyter runs
    it, through the report's own runner) and the report tests check its pages.
    """
    from safecbf.pages.report import build_report

    executed = {}
    out = tmp_path_factory.mktemp("report") / "build"
    index = build_report(out, executed=executed)
    return index, executed


# --------------------------------------------------------------------------- wrong controllers
@C.jittable
def frozen_rows(w, s):
    """Two rows that leave only w = 0: a controller that never commands anything."""
    return (w + 0.0 * s.x1, 0.0 * s.x1 - w)


@C.jittable
def unconstrained_rows(w, s):
    """One row that always holds: the CLF condition alone, without even the input bound."""
    return (1.0 + 0.0 * w + 0.0 * s.x1,)


@pytest.fixture(scope="module")
def test_controllers():
    """Register two deliberately wrong controllers for a module's tests.

    ``frozen_test`` leaves only w = 0 (it never moves); ``unconstrained_test`` keeps the CLF
    condition alone, without even the input bound. No claim of safe tracking (C5, C7, C8)
    may call either reproduced.
    """
    CONTROLLERS["frozen_test"] = Controller(frozen_rows, ("w <= 0", "w >= 0"))
    CONTROLLERS["unconstrained_test"] = Controller(unconstrained_rows, ("always",))
    yield
    del CONTROLLERS["frozen_test"], CONTROLLERS["unconstrained_test"]
