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


def _random_qps(scenario, controller, n_states, seed):
    """QPData of n_states random states (5 agents each), inside and outside the safe sets."""
    import numpy as np

    from safecbf.control.problem import build_qp
    from safecbf.control.step import StepController

    rng = np.random.default_rng(seed)
    ctrl = StepController(scenario, controller)
    out = []
    for _ in range(n_states):
        x1 = rng.uniform(-1.1, 1.1, 5) * scenario.p
        x2 = rng.uniform(-1.1, 1.1, 5) * scenario.v
        info = ctrl.local_info(x1, x2, rng.uniform(-4, 4), rng.uniform(-0.8, 0.8))
        out.append(build_qp(controller, info, scenario.slack_weight))
    return out


@pytest.fixture(scope="session")
def random_qps():
    """``random_qps(scenario, controller, n_states, seed)``: the QPData of random states (5
    agents each, inside and outside the safe sets), for the solvers' tests."""
    return _random_qps
