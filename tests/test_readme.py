"""The README's Python examples run as written (in order, sharing one namespace)."""

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


@pytest.mark.slow
def test_readme_python_examples_run():
    from safecbf.control.rows import CONTROLLERS

    saved = dict(CONTROLLERS)  # the examples register a controller; restore the registry
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    assert len(blocks) >= 2
    ns = {}
    try:
        exec(compile("\n".join(blocks), str(README), "exec"), ns)
        # what the comments promise
        res2 = ns["res2"]
        assert all(v.max() == 0 for v in res2.violations().values())
        assert res2.infeasible_steps()["count"] == 0
        assert ns["prob"].status == "optimal" and ns["step"].feasible.all()
        assert ns["table"]["p"].nunique() == 4 and ns["table"]["tracking_rms"].nunique() > 1
    finally:
        CONTROLLERS.clear()
        CONTROLLERS.update(saved)


def test_nothing_points_outside_the_repository():
    """The project states its mathematics itself: no pointer to files a clone does not have."""
    import subprocess

    root = README.parent
    files = subprocess.run(["git", "ls-files"], cwd=root, capture_output=True, text=True,
                           check=True).stdout.split()
    outside = ("../" + "shared", "spec" + ".md", "spec" + " §")  # split: this file is scanned
    hits = [(f, word) for f in files if (root / f).is_file() and not f.endswith(".png")
            for word in outside if word in (root / f).read_text(errors="ignore")]
    assert not hits, hits
    for link in re.findall(r"\]\(([^)#]+)\)", README.read_text()):
        if not link.startswith(("http://", "https://")):
            assert (root / link).exists(), link
