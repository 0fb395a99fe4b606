"""Where a study's measurements go: one JSON record per finding, written into the report build.

A notebook measures and calls the recorders of :mod:`safecbf.study.analysis`; they write
here, into :data:`RECORD_DIR_ENV`'s directory, and the report reads the records back, so every
number the report prints comes from a record of that build.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

__all__ = ["HEADLESS_ENV", "RECORD_DIR_ENV", "record_dir", "write_record"]

#: Environment variable naming the directory where notebooks write their measurements.
RECORD_DIR_ENV = "SAFECBF_RECORD_DIR"
#: Environment variable set for the kernels of :func:`safecbf.pages.execute.run_notebook` (the
#: report, the tests): no one is there to move a slider, so
#: :func:`safecbf.pages.widgets.sliders` shows none.
HEADLESS_ENV = "SAFECBF_HEADLESS"


def record_dir() -> Path | None:
    """Return the directory records go to (made if missing), or None outside a report build.

    Returns
    -------
    Path or None
    """
    d = os.environ.get(RECORD_DIR_ENV)
    if not d:
        return None
    path = Path(d)
    path.mkdir(parents=True, exist_ok=True)
    return path


def write_record(stem: str, record: dict) -> Path | None:
    """Write ``record`` as ``<stem>.json`` into the report's record directory, atomically.

    Nothing is written outside a report build (when :data:`RECORD_DIR_ENV` is unset).

    Parameters
    ----------
    stem : str
        File stem, for example ``"claim-C3"``.
    record : dict
        JSON-serialisable content.

    Returns
    -------
    Path or None
        The file written, or None outside a report build.
    """
    d = record_dir()
    if d is None:
        return None
    path = d / f"{stem}.json"
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(record, indent=1, default=float))
    os.replace(tmp, path)
    return path
