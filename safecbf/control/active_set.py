r"""An agent's QP in R^m (m = 1..3) solved exactly: a compiled dense dual active-set method.

Each agent of a team in the plane solves

.. math::

    \min_{w \in \mathbb R^m,\ \delta}\; \|w\|^2 + c\,\delta^2 \quad\text{s.t.}\quad
    a^{\rm clf}\!\cdot w + b^{\rm clf} \le \delta, \qquad A w + b \ge 0
    \quad (A \in \mathbb R^{R\times m}),

whose rows couple the axes, so the one-dimensional clip of :mod:`safecbf.control.exact` no
longer applies. Here it is solved exactly, to rounding, by the dual active-set method of
Goldfarb and Idnani (Math. Programming 27, 1983), compiled with Numba.

**The problem is a projection.** With :math:`y = (w, \sqrt c\,\delta) \in \mathbb R^{m+1}`
the objective is :math:`\|y\|^2` and every row is a half-space
:math:`\tilde n_k\cdot y + o_k \ge 0`: :math:`\tilde n_k = (A_k, 0)`, :math:`o_k = b_k` for a
row, :math:`\tilde n = (-a^{\rm clf}, 1/\sqrt c)`, :math:`o = -b^{\rm clf}` for the CLF row.
The QP asks for the point of the polyhedron nearest the origin. The CLF row is the only one
with a :math:`\delta` component, so it can always be met; the QP is feasible exactly when
:math:`\{w : A w + b \ge 0\}` is not empty.

**The method** (:func:`solve_agent_into`). Start at the unconstrained minimum :math:`y = 0`
with no active row; while some row is violated beyond the loop's tolerance, take the most
violated (by distance, :math:`s_p/\|\tilde n_p\|`) and move along the part
:math:`z` of its normal orthogonal to the active normals, while the active rows' multipliers
change by :math:`-t\,r` (:math:`r` the coordinates of :math:`\tilde n_p` on the active
normals); a multiplier reaching zero drops its row (a partial step), the new row becoming
tight adds it (a full step). The active normals stay linearly independent, so at most
:math:`m + 1` rows are active and every linear solve is at most 4 x 4: the active normals'
QR factorisation is recomputed from scratch (Householder) after each change, which at this
size costs less than updating it. After each full step the iterate is the minimum-norm point
of the active rows' intersection, and it is solved again from the data there (with its
multipliers), so that the rounding of the path does not accumulate from step to step. When
:math:`z = 0` and no active multiplier can decrease (:math:`r \le 0`),
:math:`\tilde n_p = \sum_j r_j \tilde n_j` with :math:`r_j \le 0` is a Farkas certificate: no
:math:`y` meets the active rows and row :math:`p` together, so the QP is **infeasible**, and
the returned multipliers are that certificate
(:math:`\lambda \ge 0,\ \sum_k \lambda_k A_k = 0,\ \sum_k \lambda_k b_k < 0`).

**The verdict is exact.py's, with its rounding allowance.** The loop counts a row as
violated only when :math:`\tilde n_k\cdot y + o_k < -\eta\,(|o_k| + \|\tilde n_k\|\,
\|y\|)`, :math:`\eta = 16u` (:data:`ALLOWANCE`): rows tight at the iterate (duplicates, a
third row through a vertex) then do not enter and leave it in turn. The iterate is solved
from every active row, the CLF row's :math:`\delta` included, so each of its components
carries a rounding error of the order of :math:`u\|y\|`, not of its own size: a tolerance
of a row's own terms alone would call a box row violated that the iterate meets up to that
error (and then find the rows "empty", with a certificate that is not one). The tolerance is
relative to the whole iterate: where the slack is large (:math:`\sqrt c\,\delta \gg \|w\|`)
a row may be met only to :math:`16u\|A_k\|\sqrt c\,\delta`, far below any input's scale
for the slacks the CLF rows give. The error can be larger still at a vertex of nearly
dependent rows (the iterate's error grows with their condition): there a feasible QP may
still be judged empty, with a certificate whose gap is not negative (:func:`kkt_residuals`
tells), rarely, and only where the slack is far above the rows' scale. Where this finds the
rows empty, it runs once more on the rows widened by their data allowance
:math:`b_k \to b_k + \tau_k` (:func:`row_allowance`: the allowance of
:func:`safecbf.control.exact.row_allowance`, in R^m): the QP is infeasible when those are
empty too; otherwise their minimiser is returned as optimal (a QP empty by less than its
rows' rounding, as exact.py returns the interval's upper end there). For ``m = 1`` the
widened rows are empty exactly when exact.py's widened interval is,
:math:`\max_{a_k>0}(w_k - \sigma_k) > \min_{a_k<0}(w_k + \sigma_k)`, so the verdicts agree
but within the loop's tolerance of that edge: widened rows empty by less than
:math:`\eta(|b_k| + \|A_k\|\,\|y\|)` on a row (16u relative to the whole iterate, the
slack included) are optimal here and
infeasible for exact.py, never the other way round (the tests step across the edge). A row
whose normal lies within :data:`DEPENDENCE` (relative) of the active normals' span counts
as in the span. A row with :math:`A_k = 0` holds when :math:`b_k \ge 0` and is ignored; with
:math:`b_k < 0` the QP is infeasible (its certificate that row alone). A non-finite
coefficient is infeasible, with no certificate (exact.py judges a NaN coefficient so; it
reads :math:`a_k = \pm\infty` as the bound :math:`w \gtrless 0`, which this does not). A
slack weight that is not a finite :math:`c > 0`, a loop beyond :math:`10(R + 1) + 20` steps
(never met in the tests) or a breakdown of the factorisation is ``SOLVER_FAILURE``: no
verdict.

**Why this method, not an enumeration of active sets.** Enumerating every set of at most
:math:`m + 1` rows (each a small solve, the optimum the one whose point is feasible with
non-negative multipliers) is exact too, but its count grows as :math:`R^{m+1}`: with
:math:`m = 3` and 12 rows (a box of four rows per axis) there are
:math:`\sum_{k \le 4}\binom{13}{k} = 1093` sets, against the dual method's few steps (each
adds or drops one row). The tests keep a plain enumeration (numpy, small :math:`R`) as an
independent reference.

**The box first** (:func:`box_minimiser`, :func:`rows_hold`). A team's step first solves the
QP over its axes' box rows alone, which has a closed form (the CLF row's multiplier is the
one root of a monotone piecewise-linear equation), and calls :func:`solve_agent_into` only
where that point fails one of the other rows by more than :func:`rows_hold`'s tolerance (at
most this loop's).

**Compiled once per machine.** The functions are ``numba.njit(cache=True)``, and their
compiled code reads nothing from another module (the status codes and tolerances are this
file's literals), so Numba's cache, which it invalidates when this file changes (its
modification time and size), cannot serve code compiled from stale sources elsewhere (the
limitation :mod:`~safecbf.control.codegen` works around). Numba writes the cache next to
this file (``__pycache__``), in ``$NUMBA_CACHE_DIR`` where that is set, and where neither
can be written it compiles in memory in each process (:data:`CACHED` says which).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from ..errors import ScenarioError
from .problem import INFEASIBLE, OPTIMAL, SOLVER_FAILURE

__all__ = ["ALLOWANCE", "CACHED", "DEPENDENCE", "MAX_AXES", "ActiveSetSolution",
           "box_minimiser", "kkt_residuals", "row_allowance", "rows_hold", "solve",
           "solve_agent", "solve_agent_into", "solve_batch", "solve_batch_into", "workspace"]

#: Relative rounding allowance of a row's value (16 units in the last place, as
#: :data:`safecbf.control.exact.ROUNDING_ALLOWANCE`): the loop's tolerance and the data's.
ALLOWANCE = 16 * 2.0**-53
#: A new row's normal whose part orthogonal to the active normals is at most this fraction
#: of its length counts as in their span.
DEPENDENCE = 1e-12
#: Largest number of axes ``m``.
MAX_AXES = 3

# The status codes as literals, so that the compiled (and cached) code does not depend on
# another file's constants; checked here against control.problem's at every import.
_OPTIMAL, _INFEASIBLE, _FAILURE = 0, 1, 2
if (OPTIMAL, INFEASIBLE, SOLVER_FAILURE) != (_OPTIMAL, _INFEASIBLE, _FAILURE):
    raise ImportError("safecbf.control.active_set: the status codes of control.problem changed")


#: Whether the compiled functions are cached on disk (False: compiled in memory, in each
#: process, because Numba found no directory it can write).
CACHED = True


def _jit(fn, inline="never"):
    """``njit(cache=True)``, or in memory only when Numba finds no writable cache directory."""
    global CACHED
    try:
        return njit(cache=True, inline=inline)(fn)
    except RuntimeError:  # "cannot cache function ...: no locator available"
        CACHED = False
        return njit(cache=False, inline=inline)(fn)


def _inlined(fn):
    """Return :func:`_jit` of ``fn``, inlined where it is called.

    For the loop's helpers, called per row and step, whose array arguments would otherwise
    have their references counted (atomically) at every call.
    """
    return _jit(fn, inline="always")


# --------------------------------------------------------------------------- compiled core
@_inlined
def _load_normal(k, clf_a, A, isc, out):
    """Write row ``k``'s normal in ``y = (w, sqrt(c) delta)`` into ``out`` (R: the CLF row)."""
    m = A.shape[1]
    if k < A.shape[0]:
        for i in range(m):
            out[i] = A[k, i]
        out[m] = 0.0
        return
    for i in range(m):
        out[i] = -clf_a[i]
    out[m] = isc


@_inlined
def row_allowance(k, A, b):
    r"""Return row ``k``'s data allowance :math:`\tau_k` (exact.py's :func:`row_allowance`, in R^m).

    .. math::

        \tau_k = \eta\Big(|b_k|\,\big|1 - \textstyle\sum_i \hat w_i\big|
        + \sum_i |A_{ki} + b_k|\,|\hat w_i|\Big), \qquad
        \hat w = -b_k A_k / \|A_k\|^2

    the rounding allowance of a row whose coefficients were computed from its values at
    :math:`w = 0` and :math:`w = e_i` (as :func:`~safecbf.control.problem.build_qp` does
    for ``m = 1``), at the point of its boundary nearest the origin; for ``m = 1`` that
    point is the bound :math:`-b_k/a_k` and :math:`\tau_k` is exact.py's allowance there.
    0 for a row with :math:`A_k = 0`.
    """
    m = A.shape[1]
    nn = 0.0
    for i in range(m):
        nn += A[k, i] * A[k, i]
    if not nn > 0.0:
        return 0.0
    s = -b[k] / nn
    total, spread = 0.0, 0.0
    for i in range(m):
        wi = -b[k] / A[k, 0] if m == 1 else s * A[k, i]
        total += wi
        spread += abs(A[k, i] + b[k]) * abs(wi)
    return ALLOWANCE * (abs(b[k]) * abs(1.0 - total) + spread)


@_inlined
def _offset(k, clf_b, A, b, relax):
    """Row ``k``'s constant (widened by its allowance where ``relax``); index R: the CLF row."""
    if k < b.shape[0]:
        return b[k] + row_allowance(k, A, b) if relax else b[k]
    return -clf_b


@_inlined
def _row_value(k, clf_a, clf_b, A, b, isc, y, yy, relax):
    r"""Row ``k``'s value at ``y``, the loop's tolerance on it and its normal's squared length.

    ``yy`` is :math:`\|y\|^2`: the tolerance is :math:`\eta(|o_k| + \|n_k\|\,\|y\|)`.
    """
    m = A.shape[1]
    off = _offset(k, clf_b, A, b, relax)
    s, nn = 0.0, 0.0
    if k < A.shape[0]:
        for i in range(m):
            s += A[k, i] * y[i]
            nn += A[k, i] * A[k, i]
    else:
        for i in range(m):
            s -= clf_a[i] * y[i]
            nn += clf_a[i] * clf_a[i]
        s += isc * y[m]
        nn += isc * isc
    return s + off, ALLOWANCE * (abs(off) + math.sqrt(nn * yy)), nn


@_jit
def _factor(q, n, act, clf_a, A, isc, Q, M, v):
    """Factor the ``q`` active normals, ``N = Q[:, :q] M[:q, :q]``; False: breakdown."""
    for j in range(q):
        _load_normal(act[j], clf_a, A, isc, v)
        for i in range(n):
            M[i, j] = v[i]
    for i in range(n):
        for j in range(n):
            Q[i, j] = 1.0 if i == j else 0.0
    for j in range(q):
        norm = 0.0
        for i in range(j, n):
            norm += M[i, j] * M[i, j]
        norm = math.sqrt(norm)
        if not norm > 0.0:
            return False
        alpha = -norm if M[j, j] > 0.0 else norm
        for i in range(n):
            v[i] = M[i, j] if i > j else 0.0
        v[j] = M[j, j] - alpha
        vv = 0.0
        for i in range(j, n):
            vv += v[i] * v[i]
        if vv > 0.0:
            for col in range(j + 1, q):
                t = 0.0
                for i in range(j, n):
                    t += v[i] * M[i, col]
                t *= 2.0 / vv
                for i in range(j, n):
                    M[i, col] -= t * v[i]
            for row in range(n):
                t = 0.0
                for i in range(j, n):
                    t += Q[row, i] * v[i]
                t *= 2.0 / vv
                for i in range(j, n):
                    Q[row, i] -= t * v[i]
        M[j, j] = alpha
        for i in range(j + 1, n):
            M[i, j] = 0.0
    return True


@_jit
def _polish(q, n, act, clf_b, A, b, relax, Q, M, y, g, u):
    """Solve for the active rows' minimum-norm common point ``y = N u`` and ``u``, from the data.

    ``N^T y = -o`` with ``y = Q1 g``, ``N = Q1 R``: ``R^T g = -o``, ``R u = g``. After a full
    step of the dual method this is the iterate itself, recomputed so that the rounding of
    the path does not accumulate; ``u`` is clipped at 0 (it is >= 0 up to rounding).
    """
    for j in range(q):
        t = -_offset(act[j], clf_b, A, b, relax)
        for i in range(j):
            t -= M[i, j] * g[i]
        g[j] = t / M[j, j]
    for j in range(q - 1, -1, -1):
        t = g[j]
        for col in range(j + 1, q):
            t -= M[j, col] * u[col]
        u[j] = t / M[j, j]
    for j in range(q):
        u[j] = max(u[j], 0.0)
    for i in range(n):
        t = 0.0
        for j in range(q):
            t += Q[i, j] * g[j]
        y[i] = t


@_jit
def _dual(clf_a, clf_b, A, b, isc, relax, lam, work, act):
    """Run the dual active-set loop (module text): ``(status, q)``; ``y`` and ``u`` in ``work``.

    Where infeasible, ``lam`` holds the Farkas certificate and ``act[:q]`` its rows.
    """
    m = A.shape[1]
    n_rows = A.shape[0]
    n = m + 1
    W = work.shape[1]  # the workspace's width: 4 for m <= 3, m + 2 for wider problems
    Q = work[0:W]
    M = work[W:2 * W]
    y = work[2 * W]
    d = work[2 * W + 1]
    z = work[2 * W + 2]
    r = work[2 * W + 3]
    u = work[2 * W + 4]
    v = work[2 * W + 5]
    for i in range(n):
        y[i] = 0.0
    q = 0
    _factor(0, n, act, clf_a, A, isc, Q, M, v)  # Q = I
    steps = 0
    max_steps = 10 * (n_rows + 1) + 20
    while True:
        # the most violated row, by distance
        p, worst = -1, 0.0
        yy = 0.0
        for i in range(n):
            yy += y[i] * y[i]
        for k in range(n_rows + 1):
            active = False
            for j in range(q):
                active = active or act[j] == k
            if active:
                continue
            s, tol, nn = _row_value(k, clf_a, clf_b, A, b, isc, y, yy, relax)
            if nn > 0.0 and s < -tol:
                score = s / math.sqrt(nn)
                if score < worst:
                    p, worst = k, score
        if p < 0:
            return _OPTIMAL, q
        off_p = _offset(p, clf_b, A, b, relax)
        up = 0.0
        while True:
            steps += 1
            if steps > max_steps:
                return _FAILURE, q
            _load_normal(p, clf_a, A, isc, v)
            for i in range(n):
                t = 0.0
                for j in range(n):
                    t += Q[j, i] * v[j]
                d[i] = t
            zz, zn, nn, sp = 0.0, 0.0, 0.0, off_p
            for i in range(n):
                t = 0.0
                for j in range(q, n):
                    t += Q[i, j] * d[j]
                z[i] = t
                zz += t * t
                zn += t * v[i]
                nn += v[i] * v[i]
                sp += v[i] * y[i]
            for j in range(q - 1, -1, -1):
                t = d[j]
                for col in range(j + 1, q):
                    t -= M[j, col] * r[col]
                r[j] = t / M[j, j]
            t1, drop = math.inf, -1
            for j in range(q):
                if r[j] > 0.0 and u[j] / r[j] < t1:
                    t1, drop = u[j] / r[j], j
            if zz <= DEPENDENCE * DEPENDENCE * nn:
                t2 = math.inf
            else:
                t2 = max(-sp / zn, 0.0)
            if t1 == math.inf and t2 == math.inf:
                # Farkas: n_p = sum_j r_j n_j with every r_j <= 0
                for k in range(n_rows):
                    lam[k] = 0.0
                scale = 1.0
                for j in range(q):
                    scale = max(scale, -r[j])
                if p < n_rows:
                    lam[p] = 1.0 / scale
                for j in range(q):
                    if act[j] < n_rows:
                        lam[act[j]] = -r[j] / scale
                for j in range(q, 0, -1):
                    act[j] = act[j - 1]
                act[0] = p
                return _INFEASIBLE, q + 1
            t = min(t1, t2)
            if t2 < math.inf:
                for i in range(n):
                    y[i] += t * z[i]
            for j in range(q):
                u[j] -= t * r[j]
            up += t
            if t2 <= t1:  # full step: row p joins the active set
                act[q] = p
                u[q] = up
                q += 1
                if not _factor(q, n, act, clf_a, A, isc, Q, M, v):
                    return _FAILURE, q
                _polish(q, n, act, clf_b, A, b, relax, Q, M, y, d, u)
                break
            # partial step: the active row `drop` leaves
            for j in range(drop, q - 1):
                act[j] = act[j + 1]
                u[j] = u[j + 1]
            q -= 1
            if not _factor(q, n, act, clf_a, A, isc, Q, M, v):
                return _FAILURE, q


@_jit
def solve_agent_into(clf_a, clf_b, A, b, c, w, lam, work, act):
    r"""Solve one agent's QP exactly, writing ``w`` and the multipliers in place.

    .. math::

        \min_{w,\,\delta}\; \|w\|^2 + c\,\delta^2 \quad\text{s.t.}\quad
        a^{\rm clf}\!\cdot w + b^{\rm clf} \le \delta, \qquad A w + b \ge 0

    The function a compiled loop over agents calls (no allocation); see the module's text
    for the method and its rounding rules.

    Parameters
    ----------
    clf_a : ndarray, shape (m,)
        CLF row's coefficients, ``1 <= m <= 3``.
    clf_b : float
        CLF row's constant.
    A : ndarray, shape (R, m)
        Row coefficients (``R >= 0``).
    b : ndarray, shape (R,)
        Row constants.
    c : float
        Slack weight, ``> 0``.
    w : ndarray, shape (m,)
        Output: the minimiser's ``w`` (zeros where not optimal).
    lam : ndarray, shape (R,)
        Output: where optimal, the rows' KKT multipliers of the objective as written,
        :math:`2w + \lambda^{\rm clf} a^{\rm clf} = \sum_k \lambda_k A_k`, :math:`\lambda \ge 0`,
        zero off the active set; where infeasible, a Farkas certificate:
        :math:`\lambda \ge 0`, :math:`\sum_k \lambda_k A_k = 0`,
        :math:`\sum_k \lambda_k b_k < 0`, largest entry 1 (all zero for non-finite data).
    work : ndarray, shape (2W + 6, W)
        Scratch space (:func:`workspace`: W = 4, enough for ``m <= 3``; a wider ``W >= m + 1``
        serves a problem of more variables, as the plane's least-violation policy's).
    act : ndarray of int64, shape (W,)
        Output: the active rows in ``act[:n_active]`` (index ``R`` is the CLF row).

    Returns
    -------
    delta : float
        The minimiser's slack (0 where not optimal).
    lam_clf : float
        The CLF row's multiplier, :math:`2c\delta` (0 where not optimal).
    status : int
        0 optimal, 1 infeasible, 2 solver failure.
    n_active : int
        Number of active rows (certificate rows where infeasible).
    """
    m = A.shape[1]
    n_rows = A.shape[0]
    for i in range(m):
        w[i] = 0.0
    for k in range(n_rows):
        lam[k] = 0.0
    if not (math.isfinite(c) and c > 0.0):
        return 0.0, 0.0, _FAILURE, 0
    # non-finite data: infeasible, as exact.py judges a NaN coefficient (no certificate)
    ok = math.isfinite(clf_b)
    for i in range(m):
        ok = ok and math.isfinite(clf_a[i])
    for k in range(n_rows):
        ok = ok and math.isfinite(b[k])
        for i in range(m):
            ok = ok and math.isfinite(A[k, i])
    if not ok:
        return 0.0, 0.0, _INFEASIBLE, 0
    # a row without w: holds, or makes the QP infeasible on its own
    for k in range(n_rows):
        zero = True
        for i in range(m):
            zero = zero and A[k, i] == 0.0
        if zero and b[k] < 0.0:
            lam[k] = 1.0
            act[0] = k
            return 0.0, 0.0, _INFEASIBLE, 1
    isc = 1.0 / math.sqrt(c)
    status, q = _dual(clf_a, clf_b, A, b, isc, False, lam, work, act)
    if status == _INFEASIBLE:
        # empty as computed: the verdict is the rows' widened by their allowances (exact.py's)
        status, q = _dual(clf_a, clf_b, A, b, isc, True, lam, work, act)
    if status != _OPTIMAL:
        return 0.0, 0.0, status, q
    W = work.shape[1]
    y = work[2 * W]
    u = work[2 * W + 4]
    for k in range(n_rows):
        lam[k] = 0.0
    lam_clf = 0.0
    for j in range(q):
        if act[j] < n_rows:
            lam[act[j]] = 2.0 * u[j]
        else:
            lam_clf = 2.0 * u[j]
    for i in range(m):
        w[i] = y[i]
    return y[m] * isc, lam_clf, _OPTIMAL, q


@_inlined
def _clf_part(clf_a, clf_b, lower, upper, mu):
    """``max(0, clf_a . clip(-mu clf_a, lower, upper) + clf_b)`` (:func:`box_minimiser`)."""
    total = clf_b
    for k in range(clf_a.shape[0]):
        total += clf_a[k] * min(max(-mu * clf_a[k], lower[k]), upper[k])
    return max(0.0, total)


@_inlined
def _bracketed_root(clf_a, clf_b, lower, upper, c):
    """Return the root mu > 0 of mu = c g(mu), on the piece that brackets it (box_minimiser)."""
    m = clf_a.shape[0]
    # the root lies between the largest breakpoint mu > 0 (where an axis meets a side) below
    # it and the smallest above it, told apart by the sign of mu - c g(mu)
    left, right = 0.0, math.inf
    for k in range(m):
        if clf_a[k] != 0.0:
            for side in (lower[k], upper[k]):
                t = -side / clf_a[k]
                if t > left and t < right:  # not NaN, not infinite, not 0
                    if t < c * _clf_part(clf_a, clf_b, lower, upper, t):
                        left = t
                    else:
                        right = t
    # the piece's pattern, at a point inside it: each axis free or at a side
    mid = 2.0 * left + 1.0 if right == math.inf else 0.5 * (left + right)
    big_g, big_s = clf_b, 0.0
    for k in range(m):
        t = -mid * clf_a[k]
        if t < lower[k]:
            big_g += clf_a[k] * lower[k]
        elif t > upper[k]:
            big_g += clf_a[k] * upper[k]
        else:
            big_s += clf_a[k] * clf_a[k]
    mu = c * big_g / (1.0 + c * big_s)
    return mu


@_inlined
def box_minimiser(clf_a, clf_b, lower, upper, c, w):
    r"""Solve the QP whose only rows are a box, exactly (the step's shortcut): ``w`` in place.

    .. math::

        \min_{w,\,\delta}\; \|w\|^2 + c\,\delta^2 \quad\text{s.t.}\quad
        a^{\rm clf}\!\cdot w + b^{\rm clf} \le \delta, \qquad l \le w \le u

    for a box that is not empty (:math:`l \le u`, each side finite or infinite). With
    :math:`\delta = \max(0, a^{\rm clf}\cdot w + b^{\rm clf})` eliminated, the KKT
    conditions are :math:`w = \operatorname{clip}(-\mu\,a^{\rm clf}, l, u)` axis by axis
    with the CLF row's multiplier (halved) :math:`\mu = c\,g(\mu)`,
    :math:`g(\mu) = \max(0, a^{\rm clf}\cdot\operatorname{clip}(-\mu a^{\rm clf}, l, u) +
    b^{\rm clf})`. ``g`` does not increase with :math:`\mu`, and where it is positive (where
    the root lies, unless it is 0) it is linear between the at most :math:`2m` values where
    an axis meets a side of the box, so :math:`\mu - c\,g(\mu)` increases strictly and has
    one root: where :math:`g(0) = 0` it is
    :math:`\mu = 0` (:math:`w` the point of the box nearest the origin); otherwise it lies
    on the piece between the breakpoints that bracket it (told apart by the sign of
    :math:`\mu - c\,g(\mu)`; the piece of every axis free is tried first), and there, with
    :math:`S` the free axes' :math:`\sum_k a_k^2` and :math:`G` the rest of the row
    (:math:`b^{\rm clf}` plus the clamped axes' :math:`a_k w_k`), :math:`\mu = cG/(1 + cS)`.
    For ``m = 1`` this is exact.py's clip of :math:`-c\,a b/(1 + c a^2)` into the interval.

    Parameters
    ----------
    clf_a : ndarray, shape (m,)
    clf_b : float
    lower, upper : ndarray, shape (m,)
        The box, ``lower <= upper``.
    c : float
        Slack weight, ``> 0``.
    w : ndarray, shape (m,)
        Output: the minimiser.

    Returns
    -------
    delta : float
        The minimiser's slack.
    """
    m = clf_a.shape[0]
    g0 = clf_b
    for k in range(m):
        w[k] = min(max(0.0, lower[k]), upper[k])
        g0 += clf_a[k] * w[k]
    if not g0 > 0.0:
        return 0.0
    # every axis free: mu = c b / (1 + c |a|^2), the root where it keeps each axis inside
    mu, inside = 0.0, False
    if clf_b > 0.0:
        nn = 0.0
        for k in range(m):
            nn += clf_a[k] * clf_a[k]
        mu = c * clf_b / (1.0 + c * nn)
        inside = True
        for k in range(m):
            inside = inside and lower[k] <= -mu * clf_a[k] <= upper[k]
    if not inside:
        mu = _bracketed_root(clf_a, clf_b, lower, upper, c)
    mu = max(mu, 0.0)
    total = clf_b
    for k in range(m):
        w[k] = min(max(-mu * clf_a[k], lower[k]), upper[k])
        total += clf_a[k] * w[k]
    return max(0.0, total)


@_inlined
def rows_hold(A, b, start, stop, w):
    r"""Whether rows ``start..stop-1`` of ``A w + b >= 0`` hold at ``w``, to a row's own terms.

    A row counts as holding where :math:`A_k\cdot w + b_k \ge -\eta(|b_k| +
    \sum_i |A_{ki}|\,|w_i|)`: at most the tolerance by which :func:`solve_agent_into` leaves
    a row out of its active set (:math:`\sum_i |A_{ki}|\,|w_i| \le \|A_k\|\,\|w\|
    \le \|A_k\|\,\|y\|`), so a row held here is held there too. Where the box's minimiser
    (:func:`box_minimiser`) passes it on every other row, it is the whole QP's minimiser (a
    point that minimises over fewer rows and meets the rest minimises over all of them); where
    it fails one, the active set decides. False for a non-finite row.
    """
    m = A.shape[1]
    for k in range(start, stop):
        s, mag = b[k], abs(b[k])
        for i in range(m):
            t = A[k, i] * w[i]
            s += t
            mag += abs(t)
        if not (s >= -ALLOWANCE * mag and math.isfinite(s)):  # -inf >= -inf: not a hold
            return False
    return True


@_jit
def _new_workspace():
    return np.zeros((14, 4)), np.zeros(4, dtype=np.int64)


@_jit
def solve_agent(clf_a, clf_b, A, b, c):
    """Solve one agent's QP (:func:`solve_agent_into`), allocating its outputs.

    Parameters
    ----------
    clf_a : ndarray, shape (m,)
    clf_b : float
    A : ndarray, shape (R, m)
    b : ndarray, shape (R,)
    c : float

    Returns
    -------
    w : ndarray, shape (m,)
    delta : float
    status : int
    lam : ndarray, shape (R,)
    lam_clf : float
    """
    w = np.zeros(A.shape[1])
    lam = np.zeros(A.shape[0])
    work, act = _new_workspace()
    delta, lam_clf, status, _ = solve_agent_into(clf_a, clf_b, A, b, c, w, lam, work, act)
    return w, delta, status, lam, lam_clf


@_jit
def solve_batch_into(clf_a, clf_b, A, b, c, w, delta, status, lam, lam_clf):
    """Solve ``N`` agents' QPs (:func:`solve_agent_into` on each), writing into the outputs.

    Parameters
    ----------
    clf_a : ndarray, shape (N, m)
    clf_b : ndarray, shape (N,)
    A : ndarray, shape (N, R, m)
    b : ndarray, shape (N, R)
    c : float
        Slack weight, shared by every agent.
    w : ndarray, shape (N, m)
        Output.
    delta : ndarray, shape (N,)
        Output.
    status : ndarray of int8, shape (N,)
        Output.
    lam : ndarray, shape (N, R)
        Output.
    lam_clf : ndarray, shape (N,)
        Output.
    """
    work, act = _new_workspace()
    for i in range(clf_a.shape[0]):
        delta[i], lam_clf[i], st, _ = solve_agent_into(clf_a[i], clf_b[i], A[i], b[i], c,
                                                       w[i], lam[i], work, act)
        status[i] = st


# --------------------------------------------------------------------------- Python API
class ActiveSetSolution(NamedTuple):
    """Solutions of one or ``N`` agents' QPs (arrays with a leading axis ``N`` for a batch).

    Attributes
    ----------
    w : ndarray, shape (m,) or (N, m)
        Minimiser (zeros where not optimal).
    delta : float or ndarray, shape (N,)
        Slack.
    status : int or ndarray of int8, shape (N,)
        :data:`~safecbf.control.problem.OPTIMAL`, ``INFEASIBLE`` or ``SOLVER_FAILURE``.
    lam : ndarray, shape (R,) or (N, R)
        Rows' multipliers where optimal, a Farkas certificate where infeasible (zero for
        non-finite data).
    lam_clf : float or ndarray, shape (N,)
        CLF row's multiplier (``2 c delta``).
    """

    w: np.ndarray
    delta: float | np.ndarray
    status: int | np.ndarray
    lam: np.ndarray
    lam_clf: float | np.ndarray


def _array(x, name: str, ndim: int) -> np.ndarray:
    try:
        arr = np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        raise ScenarioError(f"{name} = {x!r}: got a value that is not numeric, expected an "
                            f"array of {ndim} dimension(s)", parameter=name) from None
    if arr.ndim != ndim:
        raise ScenarioError(f"{name}: got shape {arr.shape}, expected {ndim} dimension(s)",
                            parameter=name)
    return np.ascontiguousarray(arr) if ndim else arr


def _weight(slack_weight) -> float:
    try:
        c = float(slack_weight)
    except (TypeError, ValueError):
        c = math.nan
    if not (math.isfinite(c) and c > 0.0):
        raise ScenarioError(f"slack_weight: got {slack_weight!r}, expected a finite number > 0",
                            parameter="slack_weight")
    return c


def _check_shapes(clf_a, clf_b, a, b, lead: tuple) -> None:
    m = clf_a.shape[-1]
    if not 1 <= m <= MAX_AXES:
        raise ScenarioError(f"clf_a: got {m} axes (shape {clf_a.shape}), expected 1 to "
                            f"{MAX_AXES}", parameter="clf_a")
    if clf_b.shape != lead:
        raise ScenarioError(f"clf_b: got shape {clf_b.shape}, expected {lead}",
                            parameter="clf_b")
    if a.shape[:len(lead)] != lead or a.shape[-1] != m:
        raise ScenarioError(f"a: got shape {a.shape}, expected {(*lead, 'R', m)}",
                            parameter="a")
    if b.shape != a.shape[:-1]:
        raise ScenarioError(f"b: got shape {b.shape}, expected {a.shape[:-1]} (a's rows)",
                            parameter="b")


def solve(clf_a, clf_b, a, b, slack_weight) -> ActiveSetSolution:
    r"""Solve one agent's QP exactly, checking its arguments.

    .. math::

        \min_{w,\,\delta}\; \|w\|^2 + c\,\delta^2 \quad\text{s.t.}\quad
        a^{\rm clf}\!\cdot w + b^{\rm clf} \le \delta, \qquad a\,w + b \ge 0

    Parameters
    ----------
    clf_a : array_like, shape (m,)
        CLF row, ``1 <= m <= 3``.
    clf_b : float
        CLF row's constant.
    a : array_like, shape (R, m)
        Rows.
    b : array_like, shape (R,)
        Rows' constants.
    slack_weight : float
        ``c > 0``.

    Returns
    -------
    ActiveSetSolution
        ``w`` of shape (m,), ``lam`` of shape (R,), scalars otherwise.

    Raises
    ------
    ScenarioError
        For a shape that does not fit, ``m`` outside 1..3 or a weight that is not > 0.
    """
    clf_a, a, b = _array(clf_a, "clf_a", 1), _array(a, "a", 2), _array(b, "b", 1)
    clf_b = _array(clf_b, "clf_b", 0)
    _check_shapes(clf_a, clf_b, a, b, ())
    w, delta, status, lam, lam_clf = solve_agent(clf_a, float(clf_b), a, b,
                                                 _weight(slack_weight))
    return ActiveSetSolution(w, float(delta), int(status), lam, float(lam_clf))


def solve_batch(clf_a, clf_b, a, b, slack_weight) -> ActiveSetSolution:
    """Solve ``N`` agents' QPs exactly (compiled loop), checking the arguments.

    Parameters
    ----------
    clf_a : array_like, shape (N, m)
        CLF rows, ``1 <= m <= 3``.
    clf_b : array_like, shape (N,)
        CLF constants.
    a : array_like, shape (N, R, m)
        Rows.
    b : array_like, shape (N, R)
        Rows' constants.
    slack_weight : float
        ``c > 0``, shared.

    Returns
    -------
    ActiveSetSolution
        Arrays with a leading axis of length ``N``.

    Raises
    ------
    ScenarioError
        For a shape that does not fit, ``m`` outside 1..3 or a weight that is not > 0.
    """
    clf_a, a = _array(clf_a, "clf_a", 2), _array(a, "a", 3)
    clf_b, b = _array(clf_b, "clf_b", 1), _array(b, "b", 2)
    _check_shapes(clf_a, clf_b, a, b, clf_a.shape[:1])
    n, m = clf_a.shape
    out = ActiveSetSolution(np.zeros((n, m)), np.zeros(n), np.zeros(n, dtype=np.int8),
                            np.zeros(b.shape), np.zeros(n))
    solve_batch_into(clf_a, clf_b, a, b, _weight(slack_weight), *out)
    return out


def workspace():
    """Scratch arrays of :func:`solve_agent_into`, allocated once per loop.

    Returns
    -------
    work : ndarray, shape (14, 4)
    act : ndarray of int64, shape (4,)
    """
    return np.zeros((14, 4)), np.zeros(4, dtype=np.int64)


# --------------------------------------------------------------------------- KKT check
def kkt_residuals(clf_a, clf_b, a, b, slack_weight, sol: ActiveSetSolution) -> dict:
    r"""Relative residuals of one agent's solution: optimality conditions, or the certificate.

    Where ``sol.status`` is optimal, each is a violation relative to the scale of its terms:

    * ``primal``: :math:`\max_k \max(0, -(A_k w + b_k)) / (|b_k| + \|A_k\|\|y\|)`, with
      :math:`y = (w, \sqrt c\,\delta)` as the loop's tolerance has it, and the CLF row's
      :math:`\max(0, a^{\rm clf}\cdot w + b^{\rm clf} - \delta)` over its terms;
    * ``dual``: the most negative multiplier over the multipliers' scale;
    * ``stationarity``: :math:`\|2w + \lambda^{\rm clf}a^{\rm clf} - \sum_k\lambda_k A_k\|`
      and :math:`|2c\delta - \lambda^{\rm clf}|`, over the terms' magnitudes;
    * ``complementarity``: :math:`\max_k \lambda_k |A_k w + b_k|` (and the CLF row's) over
      :math:`\|\lambda\|\,` times the rows' scale.

    Where infeasible, ``certificate``: the Farkas conditions :math:`\lambda \ge 0`,
    :math:`\sum_k \lambda_k A_k = 0` (relative to :math:`\sum_k \lambda_k \|A_k\|`), and
    ``gap``: :math:`\sum_k \lambda_k b_k` over :math:`\sum_k \lambda_k |b_k|`, which must be
    negative (by more than rounding) for the certificate to prove anything.

    Parameters
    ----------
    clf_a : array_like, shape (m,)
    clf_b : float
    a : array_like, shape (R, m)
    b : array_like, shape (R,)
    slack_weight : float
    sol : ActiveSetSolution
        One agent's solution (:func:`solve`).

    Returns
    -------
    dict
        The residuals named above (floats; 0 is exact), for the solution's status.
    """
    clf_a, a, b = (np.asarray(x, dtype=float) for x in (clf_a, a, b))
    a = a.reshape(len(b), len(clf_a))
    w, lam = np.asarray(sol.w, dtype=float), np.asarray(sol.lam, dtype=float)
    c = float(slack_weight)
    norms = np.linalg.norm(a, axis=1)
    if sol.status == INFEASIBLE:
        weight = float(lam @ norms) + 1e-300
        return {"certificate": max(float(np.linalg.norm(lam @ a)) / weight,
                                   float(max(0.0, -lam.min(initial=0.0)))),
                "gap": float(lam @ b) / (float(lam @ np.abs(b)) + 1e-300),
                "clf_multiplier": abs(float(sol.lam_clf))}
    tiny = 1e-300
    rows = a @ w + b
    row_scale = np.abs(b) + norms * math.hypot(float(np.linalg.norm(w)),
                                               math.sqrt(c) * float(sol.delta)) + tiny
    clf_val = float(clf_a @ w) + float(clf_b) - float(sol.delta)
    clf_scale = abs(float(clf_b)) + np.linalg.norm(clf_a) * np.linalg.norm(w) + \
        abs(float(sol.delta)) + tiny
    primal = max(float(np.max(np.maximum(0.0, -rows) / row_scale, initial=0.0)),
                 max(0.0, clf_val) / clf_scale)
    lam_scale = float(np.abs(lam).sum()) + abs(float(sol.lam_clf)) + tiny
    dual = max(0.0, -float(lam.min(initial=0.0)), -float(sol.lam_clf)) / lam_scale
    grad = 2.0 * w + sol.lam_clf * clf_a - lam @ a
    grad_scale = 2.0 * np.linalg.norm(w) + abs(sol.lam_clf) * np.linalg.norm(clf_a) + \
        float(np.abs(lam) @ norms) + tiny
    stat = max(float(np.linalg.norm(grad)) / grad_scale,
               abs(2.0 * c * sol.delta - sol.lam_clf) / (2.0 * c * abs(sol.delta)
                                                        + abs(sol.lam_clf) + tiny))
    comp = max(float(np.max(np.abs(lam * rows) / row_scale, initial=0.0)),
               abs(sol.lam_clf * clf_val) / clf_scale) / lam_scale
    return {"primal": primal, "dual": dual, "stationarity": stat, "complementarity": comp}
