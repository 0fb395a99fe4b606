"""The paper's objects: the constraint families, a scenario, the drift, the paper's scenarios.

Read in this order:

* :mod:`~safecbf.model.constraints` — every equation of the paper as one function: desired
  dynamics (3), the CLF condition (7), the CBF families (8), (10), (11)/(12), the input bound (9)
  and the sampled-data conditions (S1)-(S3);
* :mod:`~safecbf.model.distance` — beyond the paper, in R^m: the braking-distance and exponential
  distance barriers to neighbours and obstacles, what is proved of their feasibility, and the
  exact smallest distance between samples (mathematics §10);
* :mod:`~safecbf.model.band` — the band ``|d - f_hat| <= alpha`` the controller is designed for;
* :mod:`~safecbf.model.scenario` — :class:`~safecbf.model.scenario.Scenario`: a team, its
  graph, bounds and leader, checked;
* :mod:`~safecbf.model.disturbances` — drifts inside the band, adversaries, the plant;
* :mod:`~safecbf.model.scenarios` — the paper's scenarios (Figs. 1-6), rings, ``vary``.

Nothing here imports from the layers above (control, run, study, pages).
"""
