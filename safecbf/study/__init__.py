"""Judged conclusions: the paper's claims and criteria, the robustness study, the report's records.

* :mod:`~safecbf.study.records` — where measurements are written for the report;
* :mod:`~safecbf.study.claims` — claims C1-C9, each judged by a criterion stated once;
* :mod:`~safecbf.study.robustness` — the claims re-judged on random teams;
* :mod:`~safecbf.study.analysis` — feasibility maps, solver agreement, the notebooks' recorders.
"""
