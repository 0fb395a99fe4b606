"""The README's Python examples run as written (in order, sharing one namespace)."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_examples_run():
    from safecbf.qp import CONTROLLERS

    saved = dict(CONTROLLERS)  # the examples register a controller; restore the registry
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    assert len(blocks) >= 2
    try:
        exec(compile("\n".join(blocks), str(README), "exec"), {})
    finally:
        CONTROLLERS.clear()
        CONTROLLERS.update(saved)
