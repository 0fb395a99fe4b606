import os

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")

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
