import os

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")

from safecbf.scenarios import paper  # noqa: E402


@pytest.fixture(scope="session")
def fig3():
    return paper("fig3")
