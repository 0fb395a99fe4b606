"""Many steps: the closed loop simulated, its metrics, its result and file, and sweeps of scenarios.

Read in this order:

* :mod:`~safecbf.run.metrics` — what a run accumulates as it goes (excess over each bound,
  between samples too; barrier minima; tracking);
* :mod:`~safecbf.run.compiled` — the whole run compiled, from the step's own snippets;
* :mod:`~safecbf.run.result_file` and :mod:`~safecbf.run.result` — a run's arrays and metrics,
  on disk and in memory;
* :mod:`~safecbf.run.progress` — progress on stderr;
* :mod:`~safecbf.run.driver` — :func:`~safecbf.run.driver.simulate`;
* :mod:`~safecbf.run.desired` — the desired dynamics (3) alone;
* :mod:`~safecbf.run.sweeps` — many scenarios, one row each.

Imports only from :mod:`safecbf.control.step` and :mod:`safecbf.model` below it.
"""
