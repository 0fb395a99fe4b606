r"""One control step of a team in R^m: per-axis box rows, distance rows, the CLF row, solved.

Beyond the paper (mathematics §10, §11). Agent :math:`i` of a
:class:`~safecbf.model.plane.PlaneScenario` solves

.. math::

    \min_{w_i \in \mathbb R^m,\ \delta_i}\; \|w_i\|^2 + c\,\delta_i^2 \quad\text{s.t.}\quad
    \sum_k V_k(w_{ik}) \le \delta_i, \qquad \text{box rows of every axis}, \qquad
    \text{distance rows} \ge 0

* the CLF row is the paper's (7) on each axis's formation error, summed over the axes:
  :math:`\xi_{ik} = \sum_j a_{ij}\big((p_{ik} - d_{ik}) - (p_{jk} - d_{jk})\big) +
  a_{i0}(p_{ik} - d_{ik} - p_{0k})`, the desired velocity (3) per axis, and
  :func:`~safecbf.model.constraints.clf_condition` of each axis added up (with
  :math:`|d_{ik}| \le \alpha_i` per axis its robust term is :math:`2\alpha_i\|e_i\|_1`);
* the box rows are the controller's rows of :mod:`safecbf.control.rows` (QP2: (11), (12),
  (8), (9); QP1: (10), (8), (9); CLF: (9)) on each axis, each in that axis's input alone:
  every axis obeys exactly the paper's rows, from the same functions, no formula copied;
* the distance rows (QP2: :func:`~safecbf.model.distance.braking_distance_row`, QP1:
  :func:`~safecbf.model.distance.exponential_distance_row`; CLF: none) for every neighbour
  whose centre lies within the sensing radius (the run finds them by :func:`cell_pairs`, a
  compiled cell list, :math:`O(N)`; :func:`neighbours` by a :class:`scipy.spatial.cKDTree`)
  and every obstacle whose surface does.

With ``m = 1`` and no distance row the QP is the line's, and it is solved by the line's
closed form (:func:`~safecbf.control.exact.solve_agent_qp`), so that the plane's run is the
line's bit for bit. Otherwise the box comes first: each axis's rows leave an interval
(exact.py's, with its verdict), the box's minimiser has a closed form
(:func:`~safecbf.control.active_set.box_minimiser`), and where it meets every distance row
(:func:`~safecbf.control.active_set.rows_hold`, at most the active set's tolerance) it is the
QP's minimiser: a point that minimises over fewer rows and meets the rest minimises over
all of them. Only where a distance row fails there does the exact active set of
:mod:`safecbf.control.active_set` solve the QP with every row (each axis's box rows as the
two rows of their interval, the same set, since each is in that axis's input alone): in a
sparse team (the random team) at a few agent-steps in a hundred, in the antipodal swap,
where every agent closes in on others, at most of them.

**An infeasible step is never relaxed.** Where the rows leave no input (or a row is not
finite: two agents inside each other's safety distance), the step's status says so
(counted per agent-step by the run) and the policy decides what is applied:
``"least_violation"`` (the default of :func:`~safecbf.run.plane.simulate_plane`) keeps the
axes' box rows and minimises the largest violation :math:`t` of the distance rows (a row
that is not finite, a pair inside its safety distance, replaced by
:func:`~safecbf.model.distance.overlap_row`), by the same active set with one variable
more, and writes :math:`t` in ``violation``; each neighbour takes the shortfall on at the
next step (``carried``: its row about the agent asks :math:`t` more); where the box rows
alone are empty it brakes as ``"brake"`` does (``violation`` inf). The others, axis by axis:
``"brake"`` :math:`w_{ik} = -q_{ik}g_i\,\mathrm{sgn}(\dot p_{ik})`, full
braking on every axis; ``"midpoint"`` the line's policy on each axis's box rows (the middle
of their interval, saturated; what the paper's runs apply, and what ``m = 1`` needs to
reproduce them); ``"raise"`` stops the run
(:class:`~safecbf.errors.InfeasibleStepError`).

The step is one compiled function over the agents, generated and cached per controller as
the line's compiled step is (:mod:`safecbf.control.codegen`; its name carries the hash of
every source it compiles, the run's pieces included). The same generated module holds the
plane run's loop (:data:`RUN_TEMPLATE`, :func:`plane_module`): ``run_chunk`` runs a chunk of
steps, each the pairs within the monitor radius (the cell list's, kept between steps as
candidates within a skin while no agent has moved half of it: :func:`_kept_pairs`, the same
pairs in the same order), the sensed neighbours' lists, the formation errors, the step
(``step_into``, its scratch allocated once per run by ``workspace``), the held motion and
the held gaps of the pairs and obstacles that could matter, with the run's records and
accumulators written in place (:func:`~safecbf.run.plane.simulate_plane` calls it chunk by
chunk).
"""

from __future__ import annotations

import hashlib
import math
import types as pytypes
from pathlib import Path

import numpy as np
from numba import carray, njit, types
from numba.core.errors import NumbaError
from numba.extending import intrinsic

from ..errors import ScenarioError
from ..model import constraints as C
from ..model import distance as D
from . import active_set, codegen, exact, policies
from .rows import CONTROLLERS

__all__ = ["PLANE_CONTROLLERS", "PLANE_POLICIES", "RUN_TEMPLATE", "STEP_TEMPLATE",
           "adjacency_lists", "cell_pairs", "cell_workspace", "check_plane_controller",
           "close_pairs", "module_roots", "module_text", "neighbours", "plane_arrays",
           "plane_module", "step_kernel"]

#: The plane's controllers: each axis's box rows (a key of
#: :data:`~safecbf.control.rows.CONTROLLERS`) and the distance row family (None: no rows).
PLANE_CONTROLLERS = {
    "clf": ("clf", None),
    "qp1": ("qp1", "exponential_distance_row"),
    "qp2": ("qp2", "braking_distance_row"),
    "qp2_sd": ("qp2_sd", "sampled_distance_row"),
}
#: The distance row families that judge a whole held period (they take the sampling period
#: and the pair's acceleration bound besides the information; mathematics §11).
PERIOD_FAMILIES = ("sampled_braking_distance_row", "sampled_distance_row")
#: What an agent applies where its QP has no solution (the first three are the line's
#: POLICIES, same indices; "least_violation" is the plane's own, mathematics §11).
PLANE_POLICIES = ("midpoint", "brake", "raise", "least_violation")
#: The least-violation policy's weight: it minimises |w|^2 + (t / LV_SCALE)^2 over the input
#: and the violation t of the distance rows, so t is minimised first to a relative LV_SCALE^2.
LV_SCALE = 1e-3
if PLANE_POLICIES[:3] != policies.POLICIES:
    raise ImportError("safecbf.control.plane_step: the line's policies changed")

#: Module header: what the generated step calls.
HEADER = """\
# Generated by safecbf.control.codegen from safecbf.control.plane_step; its name carries the
# hash of every source it compiles. Sources of distance.py and active_set.py: {sources}
import math

import numpy as np

from safecbf.control import codegen as _codegen
from safecbf.control.active_set import box_minimiser, rows_hold, solve_agent_into
from safecbf.control.plane_step import _counting_lists, _kept_pairs, _unowned
from safecbf.control.exact import closed_form, solve_agent_qp
from safecbf.control.policies import fallback_input, implied_slack
from safecbf.control.problem import INFEASIBLE, OPTIMAL
from safecbf.model import constraints as C
from safecbf.model import distance as D

_SPEC = _codegen.PENDING[__name__]
ROWS, N_ROWS, CACHE = _SPEC.rows, _SPEC.n_rows, _SPEC.cache
njit = _codegen.njit
DISTANCE_ROWS = {distance_rows}
LV_SCALE = {lv_scale!r}
"""

#: The step: every agent's rows and QP, the policy where it has none (module text).
STEP_TEMPLATE = """\


@njit(cache=CACHE, error_model="numpy", inline="always")  # in the agent loop
def _keep(c, dp, b_row, w_max):
    # a row (c dp) . w + b_row >= 0 that holds for every input of the box |w_k| <= q_k g (the
    # input rows (9), which every controller keeps) is implied by them: leaving it out
    # changes neither the QP's minimiser nor its verdict. Kept where not finite (the active
    # set judges it), or where its least value over the box is below 1e-12 of its terms
    # (rounding decides there).
    least, scale = b_row, abs(b_row)
    for k in range(dp.shape[0]):
        least -= abs(c * dp[k]) * w_max[k]
        scale += abs(c * dp[k]) * w_max[k]
    return not least > 1e-12 * scale


@njit(cache=CACHE, error_model="numpy", inline="always")  # in the agent loop
def _add_distance_row(s, dt, a_bar, shortfall, least_violation, w_max, A, b, r):
    # agent i's row of one neighbour or obstacle (the overlap row (D4) inside the safety
    # distance, under least violation), less the shortfall it takes on, written as row r
    # unless the box implies it; returns (kept, inside the safety distance). dt and a_bar
    # (the pair's acceleration bound) are for the families that judge a held period. The
    # row comes along dp (its normal c * dp, written here: nothing is allocated).
    c, b_row = DISTANCE_ROW(s, dt, a_bar)
    inside = False
    if not math.isfinite(b_row) and least_violation:
        inside = True
        c, b_row = D.overlap_row_along(s)
    b_row -= shortfall
    if not _keep(c, s.dp, b_row, w_max):
        return 0, inside
    for k in range(s.dp.shape[0]):
        A[r, k] = c * s.dp[k]
    b[r] = b_row
    return 1, inside


@njit(cache=CACHE)
def _interval_rows(box, A, b):
    # the axes' box rows as the intervals they leave, the QP's first 2m rows: axis k's rows
    # are each in w_k alone, so together they are lo_k <= w_k <= up_k (exact.py's interval,
    # box[0, k] <= box[1, k]): rows 2k (w_k - lo_k >= 0) and 2k + 1 (up_k - w_k >= 0)
    m = box.shape[1]
    for k in range(m):
        for kk in range(m):
            A[2 * k, kk] = 0.0
            A[2 * k + 1, kk] = 0.0
        A[2 * k, k] = 1.0
        b[2 * k] = -box[0, k]
        A[2 * k + 1, k] = -1.0
        b[2 * k + 1] = box[1, k]


@njit(cache=True, error_model="numpy")
def _least_violation(A, b, n_box, m, wi, A2, lam2, work2, act2, clf2):
    # min |w|^2 + s^2 s.t. the box rows A w + b >= 0 (kept), the distance rows
    # A w + b + LV_SCALE s >= 0: the violation t = LV_SCALE s of the distance rows is
    # minimised first (the active set, one variable more); (t, ok): ok False where the box
    # rows alone are empty (or the solver fails), then nothing is written
    n_all = A.shape[0]
    for r in range(n_all):
        for k in range(m):
            A2[r, k] = A[r, k]
        A2[r, m] = 0.0 if r < n_box else LV_SCALE
    for k in range(m + 1):
        clf2[k] = 0.0
    _, _, st, _ = solve_agent_into(clf2, -1.0, A2[:n_all], b, 1.0, wi, lam2[:n_all], work2,
                                   act2)
    if st != OPTIMAL:
        return 0.0, False
    return LV_SCALE * wi[m], True


@njit(cache=CACHE)
def workspace(m, r_max):
    # the step's scratch arrays, for at most r_max rows (box rows, neighbours, obstacles)
    return (np.zeros((r_max, m)), np.zeros(r_max), np.zeros(r_max), np.empty((m, N_ROWS)),
            np.empty((m, N_ROWS)), np.empty(m), np.empty(m), np.empty(m), np.empty(m),
            np.zeros((14, 4)), np.zeros(4, dtype=np.int64), np.zeros((r_max, m + 1)),
            np.zeros(r_max), np.zeros(m + 2), np.zeros((2 * (m + 2) + 6, m + 2)),
            np.zeros(m + 2, dtype=np.int64), np.zeros(m + 1), np.empty((2, m)))


@njit(cache=CACHE, error_model="numpy")
def step(policy, x, v, xi, xi_dot, axis_data, agent_data, scalars, indptr, indices, centres,
         radii, w, delta, status, n_rows, violation, carried):
    # one step on its own: scratch for this step's rows (the run allocates it once)
    n, m = x.shape
    max_deg = 0
    for i in range(n):
        max_deg = max(max_deg, indptr[i + 1] - indptr[i])
    A, b, lam, boxa, boxb, clf_a, wi, dp, dv, work, act, A2, lam2, wide, work2, act2, clf2, \
        box = workspace(m, N_ROWS * m + max_deg + centres.shape[0])
    return step_into(policy, x, v, xi, xi_dot, axis_data, agent_data, scalars, indptr,
                     indices, centres, radii, w, delta, status, n_rows, violation, carried, A,
                     b, lam, boxa, boxb, clf_a, wi, dp, dv, work, act, A2, lam2, wide, work2,
                     act2, clf2, box)


@njit(cache=CACHE, error_model="numpy")
def step_into(policy, x, v, xi, xi_dot, axis_data, agent_data, scalars, indptr, indices,
              centres, radii, w, delta, status, n_rows, violation, carried, A, b, lam, boxa,
              boxb, clf_a, wi, dp, dv, work, act, A2, lam2, wide, work2, act2, clf2, box):
    n, m = x.shape
    # the scratch as views that count no references (_unowned): the caller owns it
    dp, dv, A, b, wi, clf_a = (_unowned(dp), _unowned(dv), _unowned(A), _unowned(b),
                               _unowned(wi), _unowned(clf_a))
    boxa, boxb, box, axis_view = (_unowned(boxa), _unowned(boxb), _unowned(box),
                                  _unowned(axis_data))
    sk1, sk2, seps, slam = scalars[0], scalars[1], scalars[2], scalars[3]
    sr1, sr2, sr3, sr4 = scalars[4], scalars[5], scalars[6], scalars[7]
    sc, sdt, d_s, sense = scalars[8], scalars[9], scalars[10], scalars[11]
    applied = 1 if policy == 2 else policy  # "raise" stops the run; brake meanwhile
    n_obst = centres.shape[0]
    infeasible = 0
    for i in range(n):
        clf_b = 0.0
        for k in range(m):
            x_d2, xdot_d2 = C.desired_velocity(xi[i, k], xi_dot[i, k], sk1, sk2, seps)
            s = C.LocalInfo(x[i, k], v[i, k], x_d2, xdot_d2, axis_data[0, i, k],
                            axis_data[1, i, k], axis_data[2, i, k], agent_data[0, i],
                            axis_data[3, i, k], axis_data[4, i, k], slam, sr1, sr2, sr3, sr4,
                            agent_data[1, i], sdt)
            c0 = C.clf_condition(0.0, s)
            clf_a[k] = C.clf_condition(1.0, s) - c0
            clf_b += c0
            at0 = ROWS(0.0, s)
            at_a = C.tuple_difference(ROWS(1.0, s), at0)
            for r in range(N_ROWS):
                boxa[k, r] = at_a[r]
                boxb[k, r] = at0[r]
        n_dist = 0
        overlap = False  # a pair inside its safety distance: its row is not defined
        violation[i] = 0.0
        if DISTANCE_ROWS and sense > 0.0:
            f_hat_i, w_max_i = axis_view[3, i], axis_view[2, i]  # once per agent
            for jj in range(indptr[i], indptr[i + 1]):
                j = indices[jj]
                for k in range(m):
                    dp[k] = x[i, k] - x[j, k]
                    dv[k] = v[i, k] - v[j, k]
                s = D.DistanceInfo(dp, dv, agent_data[2, i], agent_data[2, j],
                                   agent_data[0, i], f_hat_i, d_s, sr2, sr3, sr4)
                # the neighbour's shortfall last step: taken on
                kept, inside = _add_distance_row(s, sdt, agent_data[3, i] + agent_data[3, j],
                                                 carried[j] if carried[j] > 0.0 else 0.0,
                                                 policy == 3, w_max_i, A, b,
                                                 2 * m + n_dist)
                n_dist += kept
                overlap = overlap or inside
            for o in range(n_obst):
                gap = 0.0
                for k in range(m):
                    dp[k] = x[i, k] - centres[o, k]
                    dv[k] = v[i, k]
                    gap += dp[k] * dp[k]
                if math.sqrt(gap) - radii[o] <= sense:
                    s = D.DistanceInfo(dp, dv, agent_data[2, i], 0.0, agent_data[0, i],
                                       f_hat_i, radii[o] + d_s, sr2, sr3, sr4)
                    kept, inside = _add_distance_row(s, sdt, agent_data[3, i], 0.0,
                                                     policy == 3, w_max_i, A, b,
                                                     2 * m + n_dist)
                    n_dist += kept
                    overlap = overlap or inside
        n_rows[i] = n_dist
        if m == 1 and n_dist == 0:  # the line's QP: the line's closed form, bit for bit
            # (the axis's rows as the tuples the rows function returned: no array views)
            w0, d0, ok, lo, up, _ = solve_agent_qp(clf_a[0], clf_b, at_a, at0, sc)
            if not ok and policy != 2:
                w0 = fallback_input(applied, lo, up, v[i, 0], axis_data[2, i, 0])
                d0 = implied_slack(clf_a[0], clf_b, w0)
            w[i, 0], delta[i] = w0, d0
            if not ok and policy == 3:  # no distance row to give up: the box rows are empty
                violation[i] = math.inf
            status[i] = OPTIMAL if ok else INFEASIBLE
            infeasible += 0 if ok else 1
            continue
        n_all = 2 * m + n_dist
        # the box alone first: each axis's interval, with exact.py's verdict (and its upper
        # end where the interval is empty within the rows' rounding allowance), and the box's
        # minimiser in closed form; where that meets every distance row it is the QP's
        # minimiser (fewer rows, the same point), and only where one fails is the active
        # set asked, with every row
        box_ok = True
        for k in range(m):
            _, _, ok, lo, up, _ = solve_agent_qp(0.0, 0.0, boxa[k], boxb[k], sc)
            box_ok = box_ok and ok
            box[0, k], box[1, k] = min(lo, up), up
        if overlap:  # not a QP whose rows are defined: infeasible, the policy decides
            d0, st = 0.0, INFEASIBLE
        elif not box_ok:  # the box rows alone are empty: so is the QP
            d0, st = 0.0, INFEASIBLE
        else:
            d0 = box_minimiser(clf_a, clf_b, box[0], box[1], sc, wi)
            st = OPTIMAL
            if not rows_hold(A, b, 2 * m, n_all, wi):
                _interval_rows(box, A, b)
                d0, _, st, _ = solve_agent_into(clf_a, clf_b, A[:n_all], b[:n_all], sc, wi,
                                                lam[:n_all], work, act)
        status[i] = st
        if st == OPTIMAL:
            for k in range(m):
                w[i, k] = wi[k]
            delta[i] = d0
            continue
        infeasible += 1
        if policy == 3:  # least violation of the distance rows, the box rows kept
            t, ok = 0.0, False
            if box_ok:  # (where the box rows alone are empty, so are their intervals)
                _interval_rows(box, A, b)
                t, ok = _least_violation(A[:n_all], b[:n_all], 2 * m, m, wide, A2, lam2,
                                         work2, act2, clf2)
            if ok:
                total = clf_b
                for k in range(m):
                    w[i, k] = wide[k]
                    total += clf_a[k] * wide[k]
                delta[i] = max(0.0, total)
                violation[i] = max(t, 0.0)
                continue
            violation[i] = math.inf  # the box rows alone are empty: full braking per axis
        total = clf_b
        for k in range(m):  # the policy, axis by axis, on the axis's box rows
            _, _, _, _, lo, up, _ = closed_form(clf_a[k], 0.0, boxa[k], boxb[k], sc)
            w[i, k] = fallback_input(applied, lo, up, v[i, k], axis_data[2, i, k])
            total += clf_a[k] * w[i, k]
        delta[i] = max(0.0, total)
    return infeasible
"""

#: The run: chunks of steps, each the sensing, the step, the held motion and the measurements
#: between samples of :mod:`safecbf.run.plane` (module text; the run calls it chunk by chunk).
RUN_TEMPLATE = """

@njit(cache=CACHE)
def _formation_errors(indptr, indices, data, a0, x, v, offsets, lead, used, xi, xi_dot,
                      col_x, col_v, out_x, out_v):
    # per axis, the line's consensus errors of the formation errors p_i - d_i (in place)
    n, m = x.shape
    for k in range(m):
        for i in range(n):
            col_x[i] = x[i, k] - offsets[i, k]
            col_v[i] = v[i, k]
        C.consensus_errors_csr(indptr, indices, data, a0, col_x, col_v, lead[k], used[k],
                               out_x, out_v)
        for i in range(n):
            xi[i, k] = out_x[i]
            xi_dot[i, k] = out_v[i]


@njit(cache=CACHE)
def _advance(x, v, w, gain, drift, dt, half_dt2, p, vb, q, g, acc, per_agent, x_old, v_old):
    # apply the held inputs (exact motion) and fold the per-axis excesses into per_agent
    n, m = x.shape
    for i in range(n):
        for k in range(m):
            x0, v0 = x[i, k], v[i, k]
            a = gain[i] * w[i, k] + drift[i, k]
            x1, v1 = C.held_motion(x0, v0, a, dt, half_dt2)
            x_old[i, k], v_old[i, k], acc[i, k] = x0, v0, a
            x[i, k], v[i, k] = x1, v1
            per_agent[0, i] = max(per_agent[0, i], abs(x1) - p[i, k])
            if v0 * v1 < 0.0 and a != 0.0:
                per_agent[1, i] = max(per_agent[1, i], abs(x0 - v0 * v0 / (2.0 * a)) - p[i, k])
            per_agent[2, i] = max(per_agent[2, i], abs(v1) - vb[i, k])
            per_agent[3, i] = max(per_agent[3, i], abs(w[i, k] / g[i]) - q[i, k])


@njit(cache=CACHE)
def _pair_gaps(pairs, x, v, a, dt, d_s, best, per_agent, dp, dv, da):
    # smallest held distance of the pairs that could matter; (step minimum, collisions);
    # dp, dv, da: scratch of shape (m,)
    m = x.shape[1]
    step_min = math.inf
    hits = 0
    for r in range(pairs.shape[0]):
        i, j = pairs[r, 0], pairs[r, 1]
        sp, sv, sa = 0.0, 0.0, 0.0
        for k in range(m):
            dp[k] = x[i, k] - x[j, k]
            dv[k] = v[i, k] - v[j, k]
            da[k] = a[i, k] - a[j, k]
            sp += dp[k] * dp[k]
            sv += dv[k] * dv[k]
            sa += da[k] * da[k]
        bound = math.sqrt(sp) - math.sqrt(sv) * dt - 0.5 * math.sqrt(sa) * dt * dt
        if bound >= max(d_s, best, step_min):
            continue
        gap, _ = D.held_gap(dp, dv, da, dt)
        step_min = min(step_min, gap)
        per_agent[5, i] = min(per_agent[5, i], gap)
        per_agent[5, j] = min(per_agent[5, j], gap)
        if gap < d_s:
            hits += 1
    return step_min, hits


@njit(cache=CACHE)
def _obstacle_gaps(x, v, a, centres, radii, dt, d_s, best, per_agent, dp, da):
    # smallest held distance to an obstacle's surface; (step minimum, hits below D_s);
    # dp, da: scratch of shape (m,)
    n, m = x.shape
    step_min = math.inf
    hits = 0
    for i in range(n):
        sv, sa = 0.0, 0.0
        for k in range(m):
            sv += v[i, k] * v[i, k]
            sa += a[i, k] * a[i, k]
        reach = math.sqrt(sv) * dt + 0.5 * math.sqrt(sa) * dt * dt
        for o in range(centres.shape[0]):
            sp = 0.0
            for k in range(m):
                dp[k] = x[i, k] - centres[o, k]
                da[k] = a[i, k]
                sp += dp[k] * dp[k]
            if math.sqrt(sp) - radii[o] - reach >= max(d_s, best, step_min):
                continue
            gap, _ = D.held_gap(dp, v[i], da, dt)
            gap -= radii[o]
            step_min = min(step_min, gap)
            per_agent[6, i] = min(per_agent[6, i], gap)
            if gap < d_s:
                hits += 1
    return step_min, hits


@njit(cache=CACHE)
def _sensed(monitored, n_pairs, x, sense, sensed):
    # the monitored pairs whose centres are within the sensing radius, in their order
    m = x.shape[1]
    kept = 0
    for r in range(n_pairs):
        i, j = monitored[r, 0], monitored[r, 1]
        s = 0.0
        for k in range(m):
            d = x[i, k] - x[j, k]
            s += d * d
        if math.sqrt(s) <= sense:
            sensed[kept, 0] = i
            sensed[kept, 1] = j
            kept += 1
    return kept


@njit(cache=CACHE, error_model="numpy")
def run_chunk(k0, k1, every, keep, policy, has_rows, r_mon, x, v, lead_pos, used_vel,
              lap_indptr, lap_indices, lap_data, a0, offsets, axis_data, agent_data, scalars,
              centres, radii, gain, drift, dt, half_dt2, p_b, v_b, q_b, g, rec_x, rec_v, rec_w,
              rec_delta, rec_status, rec_violation, per_agent, s_pair, s_obstacle,
              s_infeasible, s_violation, counts, bests, xi, xi_dot, col_x, col_v, out_x, out_v,
              w, delta, status, n_rows, violation, carried, x_old, v_old, acc, cells, table,
              keys, grid, start, order, slot, row, low, probe, dims, shifts, monitored, sensed,
              indptr, indices, candidates, x_ref, built, A, b, lam, boxa, boxb, clf_a, wi, dp,
              dv, work, act, A2, lam2, wide, work2, act2, clf2, box):
    # steps k0 .. k1 - 1; returns the step reached: k1, or the step at which the raise
    # policy stops (before its input is applied) or the pairs outgrow their buffers
    # (counts[4]: how many, before anything of the step is done). counts: collisions,
    # obstacle hits, distance rows, first collision step (-1: none), pairs, steps completed;
    # bests: smallest pair distance and obstacle clearance so far
    n = x.shape[0]
    d_s, sense = scalars[10], scalars[11]
    # every array the steps' calls pass on, as a view that counts no references (_unowned;
    # every array here is C-contiguous and owned by the caller, simulate_plane): a callee
    # counts each of its array arguments in and out (two atomic operations), some 230 times
    # a step, which took 8 % of a five-agent run
    x, v, x_old, v_old, acc, w = (_unowned(x), _unowned(v), _unowned(x_old), _unowned(v_old),
                                  _unowned(acc), _unowned(w))
    delta, status, n_rows, violation, carried = (_unowned(delta), _unowned(status),
                                                 _unowned(n_rows), _unowned(violation),
                                                 _unowned(carried))
    lead_pos, used_vel, offsets, per_agent = (_unowned(lead_pos), _unowned(used_vel),
                                              _unowned(offsets), _unowned(per_agent))
    lap_indptr, lap_indices, lap_data, a0 = (_unowned(lap_indptr), _unowned(lap_indices),
                                             _unowned(lap_data), _unowned(a0))
    xi, xi_dot, col_x, col_v, out_x, out_v = (_unowned(xi), _unowned(xi_dot), _unowned(col_x),
                                              _unowned(col_v), _unowned(out_x), _unowned(out_v))
    axis_data, agent_data, scalars, centres, radii = (_unowned(axis_data),
                                                      _unowned(agent_data), _unowned(scalars),
                                                      _unowned(centres), _unowned(radii))
    gain, drift, p_b, v_b, q_b, g = (_unowned(gain), _unowned(drift), _unowned(p_b),
                                     _unowned(v_b), _unowned(q_b), _unowned(g))
    cells, table, keys, grid, start, order = (_unowned(cells), _unowned(table), _unowned(keys),
                                              _unowned(grid), _unowned(start), _unowned(order))
    slot, row, low, probe, dims, shifts = (_unowned(slot), _unowned(row), _unowned(low),
                                           _unowned(probe), _unowned(dims), _unowned(shifts))
    monitored, sensed, indptr, indices = (_unowned(monitored), _unowned(sensed),
                                          _unowned(indptr), _unowned(indices))
    candidates, x_ref, built = _unowned(candidates), _unowned(x_ref), _unowned(built)
    A, b, lam, boxa, boxb, clf_a, wi, dp, dv = (_unowned(A), _unowned(b), _unowned(lam),
                                                _unowned(boxa), _unowned(boxb), _unowned(clf_a),
                                                _unowned(wi), _unowned(dp), _unowned(dv))
    work, act, A2, lam2, wide, work2, act2, clf2, box = (
        _unowned(work), _unowned(act), _unowned(A2), _unowned(lam2), _unowned(wide),
        _unowned(work2), _unowned(act2), _unowned(clf2), _unowned(box))
    for k in range(k0, k1):
        # one list of pairs (the cell list's, kept as candidates while the agents move less
        # than their skin): the pairs checked between samples and those sensed
        n_mon = _kept_pairs(x, r_mon, cells, table, keys, grid, start, order, slot, row, low,
                            probe, dims, shifts, candidates, x_ref, built, monitored)
        if n_mon < 0 or n_mon > monitored.shape[0]:  # no room: the run grows the buffers
            counts[4] = -(n_mon + 1) if n_mon < 0 else n_mon  # and redoes step k
            return k
        for i in range(n + 1):
            indptr[i] = 0
        if has_rows:
            n_sensed = _sensed(monitored, n_mon, x, sense, sensed)
            _counting_lists(sensed[:n_sensed], indptr, indices[:2 * n_sensed])
        _formation_errors(lap_indptr, lap_indices, lap_data, a0, x, v, offsets, lead_pos[k],
                          used_vel[k], xi, xi_dot, col_x, col_v, out_x, out_v)
        bad = step_into(policy, x, v, xi, xi_dot, axis_data, agent_data, scalars, indptr,
                        indices, centres, radii, w, delta, status, n_rows, violation, carried,
                        A, b, lam, boxa, boxb, clf_a, wi, dp, dv, work, act, A2, lam2, wide,
                        work2, act2, clf2, box)
        # each agent's shortfall, taken on by its neighbours at the next step
        # (least_violation only: other policies leave violation at 0; inf is not carried)
        for i in range(n):
            carried[i] = violation[i] if math.isfinite(violation[i]) else 0.0
        if bad and policy == 2:
            return k
        s_infeasible[k] = bad
        largest = 0.0
        total_rows = 0
        for i in range(n):
            if violation[i] > largest or math.isnan(violation[i]):  # numpy's max: nan wins
                largest = violation[i]
            if status[i] != 0:
                per_agent[4, i] += 1.0
            per_agent[7, i] = max(per_agent[7, i], float(n_rows[i]))
            total_rows += n_rows[i]
        s_violation[k] = largest
        counts[2] += total_rows
        if keep and k % every == 0:
            j = k // every
            rec_w[j] = w
            rec_delta[j] = delta
            rec_status[j] = status
            rec_violation[j] = violation
        _advance(x, v, w, gain, drift, dt, half_dt2, p_b, v_b, q_b, g, acc, per_agent, x_old,
                 v_old)
        gap, hits = _pair_gaps(monitored[:n_mon], x_old, v_old, acc, dt, d_s, bests[0],
                               per_agent, dp, dv, wi)
        s_pair[k] = gap
        bests[0] = min(bests[0], gap)
        if hits and counts[3] < 0:
            counts[3] = k
        counts[0] += hits
        if centres.shape[0]:
            gap, hits = _obstacle_gaps(x_old, v_old, acc, centres, radii, dt, d_s, bests[1],
                                       per_agent, dp, wi)
            s_obstacle[k] = gap
            bests[1] = min(bests[1], gap)
            counts[1] += hits
        if keep and (k + 1) % every == 0:
            rec_x[(k + 1) // every] = x
            rec_v[(k + 1) // every] = v
        counts[5] = k + 1
    return k1
"""


def _sources_hash() -> str:
    """Hash of distance.py and active_set.py (overloads and literals no root reaches)."""
    text = Path(D.__file__).read_text() + Path(active_set.__file__).read_text()
    return hashlib.sha256(text.encode()).hexdigest()[:24]


def module_text(controller: str) -> str:
    """Return the generated step module of ``controller``, as it is compiled.

    Parameters
    ----------
    controller : {"clf", "qp1", "qp2", "qp2_sd"}

    Returns
    -------
    str
    """
    _, family = PLANE_CONTROLLERS[check_plane_controller(controller)]
    header = HEADER.format(sources=_sources_hash(), distance_rows=family is not None,
                           lv_scale=LV_SCALE)
    if family in PERIOD_FAMILIES:  # the family's row along dp: (c, b), normal c * dp
        pick = f"DISTANCE_ROW = D.{family}_along\n"
    else:  # a family of the information alone (none: a stand-in no step calls)
        pick = (f"\n\n@njit(cache=CACHE, error_model=\"numpy\", inline=\"always\")\n"
                f"def DISTANCE_ROW(s, dt, a_bar):\n"
                f"    return D.{family or 'braking_distance_row'}_along(s)\n")
    return header + pick + STEP_TEMPLATE + RUN_TEMPLATE


def check_plane_controller(controller) -> str:
    """Return ``controller`` if it names one of :data:`PLANE_CONTROLLERS`, else raise.

    Raises
    ------
    ScenarioError
        One line: got ..., expected one of ...
    """
    if not isinstance(controller, str) or controller not in PLANE_CONTROLLERS:
        raise ScenarioError(f"controller: got {controller!r}, expected one of "
                            f"{sorted(PLANE_CONTROLLERS)}", parameter="controller")
    return controller


_LOADED: dict[str, pytypes.ModuleType] = {}


def step_kernel(controller: str):
    r"""Return the compiled plane step of ``controller`` (compiled or loaded on first use).

    Returns
    -------
    callable
        ``step(policy, x, v, xi, xi_dot, axis_data, agent_data, scalars, indptr, indices,
        centres, radii, w, delta, status, n_rows, violation, carried) -> n_infeasible``;
        ``carried`` (N,) is each agent's shortfall of the step before (the run passes the
        last ``violation``, 0 where not finite), which its neighbours' rows take on; the arrays
        as :func:`plane_arrays` makes them, the outputs ``w`` (N, m), ``delta`` (N,),
        ``status`` (N,) int8, ``violation`` (N,) (the least-violation policy's largest
        violation of a distance row, 0 where the step is feasible, the rows were met after all
        (within the verdict's allowance) or another policy applied, inf where the box rows
        alone were empty) and ``n_rows`` (N,) int64 (each agent's
        distance rows kept:
        a row that holds for every input of the input box is implied by the input rows and
        left out, exactly) written in place.
    """
    return plane_module(controller).step


def module_roots(controller: str) -> tuple:
    """Return the functions whose source (recursively) the generated module's name hashes.

    The controller's rows function first, then what the step and the run's loop call: the
    model's conditions and held motion, the closed form, the policies, the distance rows, the
    active set, the held gap, the cell list and the neighbour lists.
    """
    box, _ = PLANE_CONTROLLERS[check_plane_controller(controller)]
    return (CONTROLLERS[box].rows, C.desired_velocity, C.clf_condition, C.LocalInfo,
            C.tuple_difference, exact.closed_form, exact.solve_agent_qp,
            exact.within_allowance, policies.fallback_input, policies.implied_slack,
            D.DistanceInfo, D.braking_distance_row_along, D.exponential_distance_row_along,
            D.sampled_braking_distance_row_along, D.sampled_distance_row_along,
            D.overlap_row_along,
            active_set.solve_agent_into, D.held_gap, C.held_motion, C.consensus_errors_csr,
            _cell_pairs, _kept_pairs, _within, _counting_lists, _unowned)


def plane_module(controller: str) -> pytypes.ModuleType:
    """Return the generated module of ``controller`` (compiled or loaded on first use).

    It holds the step (``step``, and ``step_into`` with the scratch of ``workspace``) and the
    run's compiled loop (``run_chunk``, which :func:`~safecbf.run.plane.simulate_plane` calls
    chunk by chunk, and the pieces it calls); :func:`module_text` is its text.

    Returns
    -------
    module
    """
    box, family = PLANE_CONTROLLERS[check_plane_controller(controller)]
    mod = _LOADED.get(controller)
    if mod is None:
        ctrl = CONTROLLERS[box]
        text = module_text(controller)
        roots = module_roots(controller)
        try:
            mod = codegen.generated_module("plane", controller, text, roots, ctrl.rows,
                                           len(ctrl.row_names))
        except NumbaError as exc:
            raise codegen.cannot_compile(controller, ctrl.rows, exc) from exc
        _LOADED[controller] = mod
    return mod


def plane_arrays(scenario) -> dict:
    """Return a plane scenario's data as the compiled step reads it.

    Parameters
    ----------
    scenario : PlaneScenario

    Returns
    -------
    dict
        ``axis_data`` (5, N, m): p, v, q g, f_hat, gamma per axis; ``agent_data`` (4, N):
        alpha, beta, the distance rows' usable deceleration and the bound on the norm of
        the agent's acceleration (``PlaneScenario.acceleration_bound``); ``scalars`` (12,):
        k1, k2, eps, lam, rho1..rho4, slack weight, dt, D_s, sensing radius; ``centres`` (K, m),
        ``radii`` (K,); the Laplacian's ``indptr, indices, data`` (sorted, as the line's)
        and the leader weights ``a0``.
    """
    from .step import canonical_laplacian

    sc = scenario
    L = canonical_laplacian(sc)
    axis = np.ascontiguousarray(np.stack([sc.p, sc.v, sc.w_max, sc.f_hat, sc.gamma]))
    agent = np.ascontiguousarray(np.stack([sc.alpha, sc.beta, sc.gamma_distance,
                                           sc.acceleration_bound]))
    scalars = np.array([sc.k1, sc.k2, sc.eps, sc.lam, *sc.rho, sc.slack_weight, sc.dt, sc.D_s,
                        sc.sensing_radius], dtype=float)
    return {"axis_data": axis, "agent_data": agent, "scalars": scalars,
            "centres": np.ascontiguousarray(sc.obstacles, dtype=float),
            "radii": np.ascontiguousarray(sc.radii, dtype=float),
            "indptr": L.indptr, "indices": L.indices, "data": np.asarray(L.data, dtype=float),
            "a0": np.ascontiguousarray(sc.leader_weights, dtype=float)}


def neighbours(x, radius: float):
    r"""Every agent's neighbours within ``radius`` (centres), by :class:`scipy.spatial.cKDTree`.

    A tree of the N positions is built and its pairs within the radius listed
    (:meth:`~scipy.spatial.cKDTree.query_pairs`): :math:`O(N \log N)` to build and
    :math:`O(N + P)` for the P pairs of a team whose density is bounded, not the
    :math:`O(N^2)` of every pair.

    Parameters
    ----------
    x : ndarray, shape (N, m)
    radius : float
        0: no neighbours.

    Returns
    -------
    indptr : ndarray of int64, shape (N + 1,)
    indices : ndarray of int64, shape (2P,)
        Agent ``i``'s neighbours are ``indices[indptr[i]:indptr[i + 1]]``, ascending.
    pairs : ndarray of int64, shape (P, 2)
        Each pair once, ``i < j``.
    """
    n = x.shape[0]
    pairs = close_pairs(x, radius)
    indptr, indices = adjacency_lists(pairs, n)
    return indptr, indices, pairs


def close_pairs(x, radius: float):
    """Return every pair of rows of ``x`` within ``radius``, each once (``i < j``), by cKDTree.

    Parameters
    ----------
    x : ndarray, shape (N, m)
    radius : float

    Returns
    -------
    ndarray of int64, shape (P, 2)
    """
    if radius <= 0 or x.shape[0] < 2:
        return np.zeros((0, 2), dtype=np.int64)
    from scipy.spatial import cKDTree

    return cKDTree(x).query_pairs(radius, output_type="ndarray").astype(np.int64)


def adjacency_lists(pairs, n: int):
    """Return each agent's neighbours, ascending, from a list of pairs (each once).

    A counting sort, compiled: :math:`O(N + P)`.

    Parameters
    ----------
    pairs : ndarray of int, shape (P, 2)
        Sorted by the first, then the second index (as ``query_pairs`` returns them, sorted
        here otherwise).
    n : int
        Number of agents.

    Returns
    -------
    indptr : ndarray of int64, shape (N + 1,)
    indices : ndarray of int64, shape (2P,)
    """
    pairs = np.ascontiguousarray(np.asarray(pairs, dtype=np.int64).reshape(-1, 2))
    indptr = np.zeros(n + 1, dtype=np.int64)
    indices = np.empty(2 * pairs.shape[0], dtype=np.int64)
    _counting_lists(pairs, indptr, indices)
    return indptr, indices


@intrinsic
def _data_pointer(typingctx, arr):
    # the data pointer of a C-contiguous array (typing fails for any other layout)
    if not (isinstance(arr, types.Array) and arr.layout == "C"):
        return None

    def codegen(context, builder, signature, args):
        return context.make_array(signature.args[0])(context, builder, args[0]).data

    return types.CPointer(arr.dtype)(arr), codegen


@njit(cache=True, inline="always")
def _unowned(a):
    """Return a view of the C-contiguous ``a`` that does not own (or count) its memory.

    Numba counts the references of every array a compiled function passes on, with an
    atomic operation at each end, and the step passes its scratch arrays to the row
    functions once per neighbour: over a third of a large team's run went to those counts.
    The step's scratch is allocated by its caller and outlives the step, so the step uses
    these views of it, whose counts are a test of a null pointer. Never returned or kept.
    """
    return carray(_data_pointer(a), a.shape)


@njit(cache=True)
def _counting_lists(pairs, indptr, indices):
    n = indptr.shape[0] - 1
    for r in range(pairs.shape[0]):
        indptr[pairs[r, 0] + 1] += 1
        indptr[pairs[r, 1] + 1] += 1
    for i in range(n):
        indptr[i + 1] += indptr[i]
    # indptr[i] walks list i as it fills (it ends at list i + 1's start: shifted back below,
    # so nothing is allocated); with the pairs sorted by i, then j, each list takes its
    # smaller neighbours first, ascending, then its larger ones, ascending
    for r in range(pairs.shape[0]):
        i, j = pairs[r, 0], pairs[r, 1]
        indices[indptr[j]] = i
        indptr[j] += 1
    for r in range(pairs.shape[0]):
        i, j = pairs[r, 0], pairs[r, 1]
        indices[indptr[i]] = j
        indptr[i] += 1
    for i in range(n, 0, -1):
        indptr[i] = indptr[i - 1]
    indptr[0] = 0
    for i in range(n):  # ascending within each list (a pass only, where the pairs are sorted)
        for a in range(indptr[i] + 1, indptr[i + 1]):
            v = indices[a]
            b = a - 1
            while b >= indptr[i] and indices[b] > v:
                indices[b + 1] = indices[b]
                b -= 1
            indices[b + 1] = v


def cell_pairs(x, radius: float, brute_below: int | None = None):
    r"""Return every pair of rows of ``x`` within ``radius``, each once (``i < j``): a cell list.

    Compiled uniform-grid hashing (:func:`_cell_pairs`): each point goes into the grid cell of
    side (just above) ``radius`` that holds it; each point is compared with the points of its
    own and the :math:`3^m - 1` adjacent cells only. The occupied cells are numbered through
    a dense array of the grid where the team's box holds at most :data:`DENSE_CELLS_PER_POINT`
    cells per point, and through an open-addressing hash table otherwise, so that the cost is
    :math:`O(N)` for a team whose density is bounded (every cell holds a bounded number of
    agents), whatever the box it spreads over. A pair is kept where
    :math:`\sum_k (x_{ik} - x_{jk})^2 \le r^2`, the test of
    :meth:`scipy.spatial.cKDTree.query_pairs` (:func:`close_pairs`: the same set, the tests
    hold).

    Parameters
    ----------
    x : ndarray, shape (N, m)
    radius : float
        0 or less: no pairs.
    brute_below : int, optional
        Teams of fewer points are compared pair by pair (default :data:`SMALL_TEAM`).

    Returns
    -------
    ndarray of int64, shape (P, 2)
        Sorted by ``i``, then ``j`` (the order in which the compiled run judges them).
    """
    x = np.ascontiguousarray(x, dtype=float)
    n = x.shape[0]
    ws = cell_workspace(n, x.shape[1])
    out = np.empty((max(16, 4 * n), 2), dtype=np.int64)
    brute = -1 if brute_below is None else int(brute_below)
    while True:
        count = _cell_pairs(x, float(radius), *ws, out, brute)
        if count <= out.shape[0]:
            return out[:count].copy()
        out = np.empty((count, 2), dtype=np.int64)


#: Teams of fewer agents are compared pair by pair, not through the grid.
SMALL_TEAM = 24
#: The dense grid numbers the occupied cells where the team's box (one cell of margin on every
#: side) has at most this many cells per point, plus 64; the hash table elsewhere.
DENSE_CELLS_PER_POINT = 4


def cell_workspace(n: int, m: int):
    """Return the cell list's workspaces for ``n`` points in R^m (allocated once per run).

    Returns
    -------
    tuple of ndarray
        ``cells`` (N, m) int64, ``table`` (2^k >= 2N + 2,) int64, ``keys`` (2^k, m) int64,
        ``grid`` (4N + 64,) int64, ``start`` (N + 1,) int64, ``order``, ``slot``, ``row``
        (N,) int64, ``low`` (m,), ``probe``, ``dims`` (m,) int64, ``shifts`` (3^m,) int64.
    """
    size = 4
    while size < 2 * n + 2:
        size *= 2
    return (np.empty((n, m), dtype=np.int64), np.empty(size, dtype=np.int64),
            np.empty((size, m), dtype=np.int64),
            np.empty(DENSE_CELLS_PER_POINT * n + 64, dtype=np.int64),
            np.empty(n + 1, dtype=np.int64), np.empty(n, dtype=np.int64),
            np.empty(n, dtype=np.int64), np.empty(n, dtype=np.int64), np.empty(m),
            np.empty(m, dtype=np.int64), np.empty(m, dtype=np.int64),
            np.empty(3**m, dtype=np.int64))


#: The cells' side over the radius: a hair above 1, so that two points within the radius lie
#: in the same or adjacent cells even where the division rounds (a cell list is exact for any
#: side >= the radius; the pairs are judged by their distance).
CELL_SIDE = 1.0 + 1e-9
#: A team spread over more than this many cells per axis gets larger cells (exact still; the
#: cell numbers stay far inside int64 and the division's rounding far below a cell).
MAX_CELLS_PER_AXIS = 2.0**40


@njit(cache=True, inline="always")
def _within(x, i, j, r2):
    r"""Whether rows ``i`` and ``j`` of ``x`` are within the radius: the pair lists' one test.

    :math:`\sum_k (x_{ik} - x_{jk})^2 \le r^2`, the test of
    :meth:`scipy.spatial.cKDTree.query_pairs`, summed in this order wherever a pair is judged.
    """
    d2 = 0.0
    for k in range(x.shape[1]):
        d = x[i, k] - x[j, k]
        d2 += d * d
    return d2 <= r2


@njit(cache=True)
def _cell_slot(key, table, keys, mask):
    """Return the slot of cell ``key`` in the open-addressing table (its own, or an empty one)."""
    h = np.uint64(1469598103934665603)
    for k in range(key.shape[0]):  # FNV-1a over the cell's numbers, then a 64-bit finaliser
        h = (h ^ np.uint64(key[k] & 0xFFFFFFFFFFFF)) * np.uint64(1099511628211)
    h = (h ^ (h >> np.uint64(33))) * np.uint64(0xFF51AFD7ED558CCD)
    h = h ^ (h >> np.uint64(33))
    slot = np.int64(h & np.uint64(mask))
    while table[slot] >= 0:
        same = True
        for k in range(key.shape[0]):
            if keys[slot, k] != key[k]:
                same = False
                break
        if same:
            return slot
        slot = (slot + 1) & mask
    return slot


@njit(cache=True)
def _cell_pairs(x, radius, cells, table, keys, grid, start, order, slot_of, row, low, probe,
                dims, shifts, out, brute_below=-1):
    """Write the pairs of ``x`` within ``radius`` into ``out`` (while they fit); their number.

    A team of fewer than ``brute_below`` points (-1: :data:`SMALL_TEAM`, read here so that the
    source key of the modules calling this sees it) is compared pair by pair (the same test,
    the same order): a grid costs more than the 10 pairs of 5 agents.
    """
    n, m = x.shape
    if not radius > 0.0 or n < 2:
        return 0
    r2 = radius * radius
    if n < (SMALL_TEAM if brute_below < 0 else brute_below):
        count = 0
        for i in range(n):
            for j in range(i + 1, n):
                if _within(x, i, j, r2):
                    if count < out.shape[0]:
                        out[count, 0] = i
                        out[count, 1] = j
                    count += 1
        return count
    side = radius * CELL_SIDE
    for k in range(m):  # cells counted from the team's lowest coordinate on each axis
        lo, hi = math.inf, -math.inf
        for i in range(n):
            if math.isfinite(x[i, k]):
                lo = min(lo, x[i, k])
                hi = max(hi, x[i, k])
        low[k] = lo if lo <= hi else 0.0
        if lo <= hi:
            side = max(side, (hi - lo) / MAX_CELLS_PER_AXIS)
    for k in range(m):
        dims[k] = 1
    for i in range(n):
        for k in range(m):  # one cell of margin: a point's cell numbers start at 1
            u = (x[i, k] - low[k]) / side
            c = np.int64(math.floor(u)) + 1 if math.isfinite(u) else 1
            cells[i, k] = c
            dims[k] = max(dims[k], c + 2)
    n_grid = 1.0
    for k in range(m):
        n_grid *= dims[k]
    dense = n_grid <= grid.shape[0]
    stride = 1
    for nb in range(3**m):  # the neighbours' offsets in the dense grid: -1, 0, 1 per axis
        shifts[nb] = 0
    for k in range(m):
        for nb in range(3**m):
            code = nb
            for _ in range(k):
                code //= 3
            shifts[nb] += ((code % 3) - 1) * stride
        stride *= dims[k]
    mask = table.shape[0] - 1
    if dense:
        for c in range(np.int64(n_grid)):
            grid[c] = -1
    else:
        for s in range(table.shape[0]):
            table[s] = -1
    n_cells = 0
    for i in range(n):  # each occupied cell once: its number (dense grid or table), its count
        if dense:
            s = 0
            stride = 1
            for k in range(m):
                s += cells[i, k] * stride
                stride *= dims[k]
            if grid[s] < 0:
                grid[s] = n_cells
                start[n_cells] = 0
                n_cells += 1
            slot_of[i] = grid[s]
        else:
            s = _cell_slot(cells[i], table, keys, mask)
            if table[s] < 0:
                table[s] = n_cells
                for k in range(m):
                    keys[s, k] = cells[i, k]
                start[n_cells] = 0
                n_cells += 1
            slot_of[i] = table[s]
        start[slot_of[i]] += 1
    total = 0  # a counting sort of the points by cell, ascending within each cell
    for c in range(n_cells):
        count = start[c]
        start[c] = total
        total += count
    start[n_cells] = total
    for i in range(n):
        c = slot_of[i]
        order[start[c]] = i
        start[c] += 1
    for c in range(n_cells, 0, -1):
        start[c] = start[c - 1]
    start[0] = 0
    count = 0
    for i in range(n):
        found = 0
        home = 0
        if dense:
            stride = 1
            for k in range(m):
                home += cells[i, k] * stride
                stride *= dims[k]
        for nb in range(3**m):  # the cell and its neighbours: offsets -1, 0, 1 per axis
            if dense:
                c = grid[home + shifts[nb]]
            else:
                code = nb
                for k in range(m):
                    probe[k] = cells[i, k] + (code % 3) - 1
                    code //= 3
                c = table[_cell_slot(probe, table, keys, mask)]
            if c < 0:
                continue
            for a in range(start[c], start[c + 1]):
                j = order[a]
                if j <= i:
                    continue
                if _within(x, i, j, r2):
                    row[found] = j
                    found += 1
        for a in range(1, found):  # j ascending (few: insertion sort)
            v = row[a]
            b = a - 1
            while b >= 0 and row[b] > v:
                row[b + 1] = row[b]
                b -= 1
            row[b + 1] = v
        for a in range(found):
            if count < out.shape[0]:
                out[count, 0] = i
                out[count, 1] = row[a]
            count += 1
    return count


#: The candidate pairs' skin over the radius (:func:`_kept_pairs`): the cell list runs at
#: (1 + SKIN) times the radius, and again only once an agent has moved half the skin. Ours, a
#: cost trade (more candidates against fewer cell lists): the pairs are exact for any skin > 0.
SKIN = 0.25
#: The part of half the skin an agent may move before the candidates are rebuilt (below 1, so
#: that rounding in the distances cannot matter: some 1e-16 of them against 5e-10 of the skin).
SKIN_USE = 1.0 - 1e-9


@njit(cache=True)
def _kept_pairs(x, radius, cells, table, keys, grid, start, order, slot_of, row, low, probe,
                dims, shifts, candidates, x_ref, built, out):
    r"""Write the pairs of ``x`` within ``radius`` into ``out``: the pairs of :func:`_cell_pairs`.

    The same pairs in the same order (``i``, then ``j``, ascending), from a list of candidates
    that outlives the step (a Verlet list): the cell list's pairs within :math:`(1 + s)r`
    (:data:`SKIN` :math:`= s`), kept while no agent has moved :math:`s r/2` from where it was
    when they were found (``x_ref``). Exact: two agents within :math:`r` now were within
    :math:`r + 2\cdot s r/2` then, so the pair is a candidate, and each candidate is judged by
    the cell list's own test on its distance now. ``radius`` is the same at every call on
    these candidates (a larger one would miss pairs: the caller starts over, with
    ``built[0] = -1``, for another). ``built[0]`` is the candidates' number (-1: none yet, or
    discarded: the caller sets it so when it replaces the buffers). Returns the
    number of pairs (while they fit in ``out``), or ``-(count + 1)`` where the candidates do not
    fit in ``candidates`` (nothing written; ``built[0]`` stays -1).
    """
    n, m = x.shape
    if not radius > 0.0 or n < 2:
        return 0
    outer = radius * (1.0 + SKIN)
    rebuild = built[0] < 0
    if not rebuild:
        limit = 0.5 * SKIN * radius * SKIN_USE
        limit2 = limit * limit
        for i in range(n):
            moved = 0.0
            for k in range(m):
                d = x[i, k] - x_ref[i, k]
                moved += d * d
            if not moved <= limit2:  # NaN too: the cell list decides
                rebuild = True
                break
    if rebuild:
        built[0] = -1
        found = _cell_pairs(x, outer, cells, table, keys, grid, start, order, slot_of, row,
                            low, probe, dims, shifts, candidates)
        if found > candidates.shape[0]:
            return -(found + 1)
        for i in range(n):
            for k in range(m):
                x_ref[i, k] = x[i, k]
        built[0] = found
    r2 = radius * radius
    count = 0
    for p in range(built[0]):
        i, j = candidates[p, 0], candidates[p, 1]
        if _within(x, i, j, r2):  # the cell list's own test
            if count < out.shape[0]:
                out[count, 0] = i
                out[count, 1] = j
            count += 1
    return count
