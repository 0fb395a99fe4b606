r"""The paper's conditions, each written once (reports/mathematics.md, §2–§4).

Every constraint family is a plain function ``family(w, s)`` of the transformed input ``w``
and the agent's local information ``s`` (a :class:`LocalInfo`). It returns the left-hand
side of the paper's inequality, so it can be read next to the equation:

===============================  =========================  ======================
function                         paper                      condition
===============================  =========================  ======================
:func:`clf_condition`            (7), relaxed in (13)/(17)  ``value <= delta``
:func:`velocity_cbf`             (8), (15)/(20)             ``value >= 0``
:func:`input_bound`              (9), (16)/(21)             both values ``>= 0``
:func:`exponential_position_cbf` (10), (14)                 ``value >= 0``
:func:`braking_cbf_plus`         (11), (18)                 ``value >= 0``
:func:`braking_cbf_minus`        (12), (19)                 ``value >= 0``
===============================  =========================  ======================

Each family is affine in ``w``. The same function therefore serves every solver:

* with ``w`` a :class:`cvxpy.Variable` and ``s`` one agent's numbers it returns the cvxpy
  expression of the condition (used for teaching and inspection);
* with ``w = [[0], [1]]`` (shape (2, 1)) and ``s`` holding arrays of shape (N,) it returns
  the values at ``w = 0`` and ``w = 1`` for all agents at once, i.e. the affine coefficients
  ``b = value(0)`` and ``a = value(1) - value(0)`` that
  :func:`safecbf.control.problem.build_qp` hands to both solvers;
* with ``w = 0.0`` or ``1.0`` and ``s`` one agent's floats, inside the compiled step of
  :mod:`safecbf.run.compiled`, it gives the same two values for one agent. The families are marked
  :func:`jittable` for that: Numba compiles the very same source when a compiled function
  calls it, while calls from Python (numpy arrays, cvxpy expressions) run it unchanged.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba.extending import overload, register_jitable

#: Marks a function that compiled code may call. It returns the function itself, so Python
#: callers (numpy arrays, cvxpy expressions) are unaffected; Numba compiles the same source
#: for scalars when :mod:`safecbf.run.compiled` calls it.
jittable = register_jitable


def positive_part(x):
    r"""Return :math:`\max(x, 0)`: elementwise for arrays, cvxpy's ``pos`` for an expression.

    The one primitive a condition needs when it is not affine in ``w`` (the sampled-data
    rows of mathematics §9): the same family then builds a numpy value, a compiled value
    (Numba uses the implementation registered below, ``np.maximum`` on floats) and a convex
    cvxpy expression.

    Parameters
    ----------
    x : float, ndarray or cvxpy.Expression

    Returns
    -------
    float, ndarray or cvxpy.Expression
    """
    if hasattr(x, "is_dcp"):  # a cvxpy expression
        import cvxpy as cp

        return cp.pos(x)
    return np.maximum(x, 0.0)


@overload(positive_part)
def _positive_part_compiled(x):
    # np.maximum's NaN (NaN in, NaN out), written as a branch: the ufunc on a float costs a
    # call per use in the compiled run
    return lambda x: x if (x > 0.0 or x != x) else 0.0

def tuple_difference(x, y):
    """Return ``x - y`` item by item, as a tuple (compiled: a tuple of the same length).

    Parameters
    ----------
    x, y : tuple of float, the same length

    Returns
    -------
    tuple of float
    """
    return tuple(a - b for a, b in zip(x, y, strict=True))


@overload(tuple_difference)
def _tuple_difference_compiled(x, y):
    # a literal tuple of len(x) differences, so that the items stay in registers
    items = "".join(f"x[{k}] - y[{k}], " for k in range(len(x)))
    return eval(f"lambda x, y: ({items})")  # noqa: S307 (text made here, of indices only)


#: Coefficients of :func:`tanh`, from the Cephes Math Library (S. L. Moshier, tanh.c and
#: exp.c): a rational approximation of tanh on |x| < 0.625 and of exp on |r| <= ln(2)/2,
#: and ln 2 split in a part exact in few bits and the rest (the reduction r = y - k ln 2).
TANH_P = (-9.64399179425052238628e-1, -9.92877231001918586564e1, -1.61468768441708447952e3)
TANH_Q = (1.12811678491632931402e2, 2.23548839060100448583e3, 4.84406305325125486048e3)
EXP_P = (1.26177193074810590878e-4, 3.02994407707441961300e-2, 9.99999999999999999910e-1)
EXP_Q = (3.00198505138664455042e-6, 2.52448340349684104192e-3, 2.27265548208155028766e-1,
         2.00000000000000000009e0)
LN2_HI, LN2_LO, LOG2E = 6.93145751953125e-1, 1.42860682030941723212e-6, 1.4426950408889634


def tanh(x):
    r"""Hyperbolic tangent: ``np.tanh``, and in compiled code arithmetic of its own.

    A primitive, as :func:`positive_part`. Numpy arrays get ``np.tanh``. Compiled code gets
    :func:`_tanh_compiled`'s arithmetic,

    .. math::

        \tanh x = \begin{cases}
            x + x^3 P(x^2)/Q(x^2) & |x| < 0.625,\\
            \operatorname{sign}(x)\,\big(1 - 2/(e^{2\min(|x|, 22)} + 1)\big) & |x| \ge 0.625,
        \end{cases}

    with :math:`e^{y} = 2^k e^{r}`, :math:`k = \lfloor y/\ln 2 + 1/2 \rfloor`, :math:`e^r` a
    rational function of :math:`r` (coefficients :data:`TANH_P`, :data:`TANH_Q`,
    :data:`EXP_P`, :data:`EXP_Q`) and :math:`2^k` made exactly from the six bits of
    :math:`k \le 63`. It calls no library function: ``np.tanh`` on a float is a call into
    the C library that a compiled loop must make agent by agent (38-43 ns here), while this
    the compiler runs on four agents at once (about 12 ns per value). Measured against
    extended precision on 10^6 values in each of seven ranges from 1e-300 to 30: at most
    1.42 units in the last place (the C library's ``tanh``: 2.15); exact at 0 (signed),
    ±inf and NaN. (On arrays it would cost some twenty numpy calls where ``np.tanh`` costs
    one, so numpy keeps its own; the two agree to a few units in the last place, as numpy's
    ``np.tanh`` and the C library's did.)

    Parameters
    ----------
    x : float or ndarray

    Returns
    -------
    float or ndarray
    """
    return np.tanh(x)


@overload(tanh, inline="always")  # compiled inside its caller's loop over agents
def _tanh_compiled(x):
    def impl(x):
        a = np.abs(x)
        s = np.minimum(a, 0.625)  # the small branch's argument (kept finite where unused)
        z = s * s
        small = s + s * z * (((TANH_P[0] * z + TANH_P[1]) * z + TANH_P[2])
                             / (((z + TANH_Q[0]) * z + TANH_Q[1]) * z + TANH_Q[2]))
        y = 2.0 * np.minimum(a, 22.0)
        k = np.floor(LOG2E * y + 0.5)
        r = (y - k * LN2_HI) - k * LN2_LO
        rr = r * r
        px = r * ((EXP_P[0] * rr + EXP_P[1]) * rr + EXP_P[2])
        exp_r = 1.0 + 2.0 * px / ((((EXP_Q[0] * rr + EXP_Q[1]) * rr + EXP_Q[2]) * rr
                                   + EXP_Q[3]) - px)
        # 2**k from the six bits of k <= 63: each factor is 1 or an exact power of two
        k1 = np.floor(k * 0.5)
        k2 = np.floor(k1 * 0.5)
        k3 = np.floor(k2 * 0.5)
        k4 = np.floor(k3 * 0.5)
        k5 = np.floor(k4 * 0.5)
        scale = ((1.0 + (k - 2.0 * k1)) * (1.0 + 3.0 * (k1 - 2.0 * k2))
                 * (1.0 + 15.0 * (k2 - 2.0 * k3)) * (1.0 + 255.0 * (k3 - 2.0 * k4))
                 * (1.0 + 65535.0 * (k4 - 2.0 * k5)) * (1.0 + 4294967295.0 * k5))
        big = 1.0 - 2.0 / (exp_r * scale + 1.0)  # 1.0 exactly from |x| = 22 on, NaN for NaN
        # the branch, as arithmetic: m is 1.0 or 0.0 and both values are finite (or NaN for
        # NaN), so this is exactly one of them (a conditional here, inlined into the caller,
        # trips Numba's check of the variables it inlines)
        m = 1.0 * (a < 0.625)
        return np.copysign(m * small + (1.0 - m) * big, x)
    return impl


__all__ = [
    "LocalInfo",
    "braking_barriers",
    "braking_cbf_minus",
    "braking_cbf_plus",
    "braking_end_velocity",
    "clf_condition",
    "consensus_errors",
    "consensus_errors_csr",
    "desired_velocity",
    "exponential_position_cbf",
    "h_r_minus",
    "h_r_plus",
    "held_motion",
    "in_sampled_safe_set",
    "input_bound",
    "jittable",
    "max_acceleration",
    "position_barrier",
    "positive_part",
    "sampled_braking_minus",
    "sampled_braking_minus_bound",
    "sampled_braking_plus",
    "sampled_braking_plus_bound",
    "sampled_deceleration",
    "sampled_input_bound",
    "sampled_position_bound",
    "sampled_velocity_cbf",
    "sampling_bound",
    "tanh",
    "theorem1_bound",
    "tuple_difference",
    "velocity_barrier",
    "velocity_cbf",
    "worst_case_end",
]

KAPPA = 0.2785  # the constant of Theorem 1 (|x| - x tanh(x/eps) <= kappa*eps)


# --------------------------------------------------------------------------- barrier values
@jittable
def velocity_barrier(x2, v):
    r"""Velocity barrier :math:`h_{si} = v_i^2 - x_{i2}^2` (§4).

    Parameters
    ----------
    x2, v : ndarray, shape (N,) or broadcastable
        Velocities and velocity bounds.

    Returns
    -------
    ndarray
        :math:`h_s`, positive strictly inside the velocity constraint.
    """
    return v**2 - x2**2


@jittable
def position_barrier(x1, p):
    r"""Position barrier :math:`h_{ri} = p_i^2 - x_{i1}^2` of the exponential CBF (10).

    Parameters
    ----------
    x1, p : ndarray, shape (N,) or broadcastable
        Positions and position bounds.

    Returns
    -------
    ndarray
        :math:`h_r`.
    """
    return p**2 - x1**2


@jittable
def h_r_plus(x1, x2, p, gamma):
    r"""Braking-distance barrier towards :math:`+p` (§4).

    .. math::

        h^+_{ri} = p_i - x_{i1} - \frac{\max(x_{i2}, 0)^2}{2\gamma_i}

    which is the paper's piecewise definition: the braking distance
    :math:`x_{i2}^2/(2\gamma_i)` counts only while the agent moves towards :math:`+p`.

    Parameters
    ----------
    x1, x2 : ndarray, shape (N,) or broadcastable
        Positions and velocities.
    p, gamma : ndarray, shape (N,)
        Position bounds and guaranteed decelerations :math:`\gamma = q g - \alpha - \beta`.

    Returns
    -------
    ndarray
        Positive when the agent can stop before :math:`+p`.
    """
    return p - x1 - positive_part(x2) ** 2 / (2 * gamma)


@jittable
def h_r_minus(x1, x2, p, gamma):
    r"""Braking-distance barrier towards :math:`-p` (§4).

    .. math::

        h^-_{ri} = p_i + x_{i1} - \frac{\min(x_{i2}, 0)^2}{2\gamma_i}

    Parameters
    ----------
    x1, x2 : ndarray, shape (N,) or broadcastable
        Positions and velocities.
    p, gamma : ndarray, shape (N,)
        Position bounds and guaranteed decelerations.

    Returns
    -------
    ndarray
        Positive when the agent can stop before :math:`-p`.
    """
    return p + x1 - positive_part(-x2) ** 2 / (2 * gamma)


@jittable
def braking_barriers(x1, x2, p, gamma):
    """Both braking-distance barriers, :func:`h_r_plus` and :func:`h_r_minus`.

    Parameters
    ----------
    x1, x2 : ndarray, shape (N,) or broadcastable
        Positions and velocities.
    p, gamma : ndarray, shape (N,)
        Position bounds and guaranteed decelerations.

    Returns
    -------
    h_plus, h_minus : ndarray
    """
    return h_r_plus(x1, x2, p, gamma), h_r_minus(x1, x2, p, gamma)


# --------------------------------------------------------------------------- desired dynamics
@jittable
def consensus_errors_csr(indptr, indices, data, leader_weights, x1, x2, x01, x02, xi, xi_dot):
    r"""Local consensus errors :math:`\xi_i` and :math:`\dot\xi_i` (§2, §3), written into arrays.

    .. math::

        \xi_i = \sum_{j=0}^N a_{ij}(x_{i1} - x_{j1}), \qquad
        \dot\xi_i = \sum_{j=0}^N a_{ij}(x_{i2} - x_{j2})

    computed as :math:`\xi = L x_1 + a_0 \circ (x_1 - x_{01})` with the follower graph's
    Laplacian :math:`L = D - A` in compressed-row form (the term :math:`j = 0` is the leader's).
    Each row of :math:`L x` is summed in stored order from 0, as scipy's ``csr_array @ x``
    does. This is the one definition: :func:`consensus_errors` calls it compiled, and the
    compiled run (:mod:`safecbf.run.compiled`) calls it on preallocated arrays, so nothing is
    allocated per step.

    Parameters
    ----------
    indptr, indices, data : ndarray
        The Laplacian's compressed rows (scipy's ``csr_array`` fields).
    leader_weights : ndarray, shape (N,)
        :math:`a_{i0}`.
    x1, x2 : ndarray, shape (N,)
        Follower positions and velocities.
    x01, x02 : float
        Leader position, and the leader velocity the followers use (0 when unknown).
    xi, xi_dot : ndarray, shape (N,)
        Outputs, overwritten.
    """
    for i in range(x1.shape[0]):
        lx1, lx2 = 0.0, 0.0  # row i of L x1 and L x2
        for jj in range(indptr[i], indptr[i + 1]):
            lx1 += data[jj] * x1[indices[jj]]
            lx2 += data[jj] * x2[indices[jj]]
        xi[i] = lx1 + leader_weights[i] * (x1[i] - x01)
        xi_dot[i] = lx2 + leader_weights[i] * (x2[i] - x02)


_consensus_errors_compiled = None


def _csr_fields(laplacian):
    """``indptr, indices, data`` of a Laplacian (scipy sparse, compressed rows, or dense)."""
    if not all(hasattr(laplacian, f) for f in ("indptr", "indices", "data")) or getattr(
            laplacian, "format", "csr") != "csr":
        import scipy.sparse as sp

        laplacian = sp.csr_array(laplacian)
    return laplacian.indptr, laplacian.indices, np.asarray(laplacian.data, dtype=float)


def consensus_errors(laplacian, leader_weights, x1, x2, x01, x02):
    r"""Local consensus errors :math:`\xi_i` and :math:`\dot\xi_i` (§2, §3).

    .. math::

        \xi_i = \sum_{j=0}^N a_{ij}(x_{i1} - x_{j1}), \qquad
        \dot\xi_i = \sum_{j=0}^N a_{ij}(x_{i2} - x_{j2})

    :func:`consensus_errors_csr` (the definition), compiled, on fresh output arrays.

    Parameters
    ----------
    laplacian : sparse array, shape (N, N)
        L = D - A of the follower graph (a dense array is converted to compressed rows).
    leader_weights : ndarray, shape (N,)
        :math:`a_{i0}`.
    x1, x2 : ndarray, shape (N,)
        Follower positions and velocities.
    x01, x02 : float
        Leader position, and the leader velocity the followers use (0 when unknown).

    Returns
    -------
    xi, xi_dot : ndarray, shape (N,)
    """
    global _consensus_errors_compiled
    if _consensus_errors_compiled is None:
        from numba import njit

        _consensus_errors_compiled = njit(cache=True)(consensus_errors_csr)
    indptr, indices, data = _csr_fields(laplacian)
    x1 = np.ascontiguousarray(x1, dtype=float)
    x2 = np.ascontiguousarray(x2, dtype=float)
    a0 = np.ascontiguousarray(np.broadcast_to(np.asarray(leader_weights, dtype=float),
                                              x1.shape))
    xi, xi_dot = np.empty(x1.shape), np.empty(x1.shape)
    _consensus_errors_compiled(indptr, indices, data, a0, x1, x2, float(x01), float(x02), xi,
                               xi_dot)
    return xi, xi_dot


@register_jitable(inline="always")  # compiled inside its caller's loop over agents
def desired_velocity(xi, xi_dot, k1, k2, eps):
    r"""Desired velocity (3) and its time derivative.

    .. math::

        x^d_{i2} = -k_1\tanh(\xi_i) - k_2\tanh(\xi_i/\varepsilon), \qquad
        \dot x^d_{i2} = -\big[k_1\,\mathrm{sech}^2(\xi_i)
            + \tfrac{k_2}{\varepsilon}\,\mathrm{sech}^2(\xi_i/\varepsilon)\big]\,\dot\xi_i

    Parameters
    ----------
    xi, xi_dot : ndarray, shape (N,)
        Consensus errors and their rates.
    k1, k2, eps : float
        Gains of (3).

    Returns
    -------
    x_d2, xdot_d2 : ndarray, shape (N,)
    """
    t1 = tanh(xi)  # np.tanh; in compiled code, arithmetic that runs on several agents at once
    t2 = tanh(xi / eps)
    x_d2 = -k1 * t1 - k2 * t2
    xdot_d2 = -(k1 * (1.0 - t1 * t1) + (k2 / eps) * (1.0 - t2 * t2)) * xi_dot
    return x_d2, xdot_d2


class LocalInfo(NamedTuple):
    r"""What agent i knows when it solves its QP: its state, its consensus terms, its bounds.

    All array attributes have shape (N,) (one entry per agent) or are scalars; the families
    below broadcast over them. Inside compiled code every attribute is one agent's float
    (a named tuple, so that Numba can build and read it).

    Attributes
    ----------
    x1, x2 : ndarray
        Position and velocity.
    x_d2, xdot_d2 : ndarray
        Desired velocity (3) and its derivative.
    p, v, w_max : ndarray
        Position bound, velocity bound, and the bound :math:`q_i g_i` on ``w``.
    alpha, f_hat, gamma : ndarray
        Uncertainty bound, nominal drift, guaranteed deceleration.
    lam, rho1, rho2, rho3, rho4 : float
        CLF rate and CBF rates.
    beta : ndarray
        Bound on the nominal drift, :math:`|\hat f_i| \le \beta_i` (default 0; used by the
        sampled-data rows, mathematics §9).
    dt : float
        Sampling period :math:`\Delta t` over which ``w`` is held (default 0; used by the
        sampled-data rows only).
    """

    x1: np.ndarray
    x2: np.ndarray
    x_d2: np.ndarray
    xdot_d2: np.ndarray
    p: np.ndarray
    v: np.ndarray
    w_max: np.ndarray
    alpha: np.ndarray
    f_hat: np.ndarray
    gamma: np.ndarray
    lam: float
    rho1: float
    rho2: float
    rho3: float
    rho4: float
    beta: np.ndarray = 0.0
    dt: float = 0.0

    def agent(self, i: int) -> LocalInfo:
        """Return agent ``i``'s information alone, as Python floats.

        Parameters
        ----------
        i : int
            Zero-based agent index.

        Returns
        -------
        LocalInfo
            Scalar fields, convenient for building one agent's cvxpy expressions.
        """
        vals = {}
        for name in self._fields:
            val = getattr(self, name)
            vals[name] = float(np.broadcast_to(val, np.shape(self.x1))[i]) if np.ndim(val) else \
                float(val)
        return LocalInfo(**vals)


# --------------------------------------------------------------------------- constraint families
@jittable
def clf_condition(w, s: LocalInfo):
    r"""Robust CLF consensus condition (7); the QPs require ``value <= delta``, (13)/(17).

    .. math::

        2(x_{i2} - x^d_{i2})w_i + 2\alpha_i|x_{i2} - x^d_{i2}|
        + 2(x_{i2} - x^d_{i2})(\hat f_i - \dot x^d_{i2}) + \lambda(x_{i2} - x^d_{i2})^2

    Parameters
    ----------
    w : ndarray or cvxpy.Expression
        Transformed input (see module docstring).
    s : LocalInfo
        Local information.

    Returns
    -------
    ndarray or cvxpy.Expression
        Left-hand side of (7).
    """
    e = s.x2 - s.x_d2
    return 2 * e * w + 2 * s.alpha * np.abs(e) + 2 * e * (s.f_hat - s.xdot_d2) + s.lam * e**2


@jittable
def velocity_cbf(w, s: LocalInfo):
    r"""Robust velocity CBF condition (8): ``value >= 0``.

    .. math::

        -2x_{i2}w_i - 2x_{i2}\hat f_i - 2\alpha_i|x_{i2}| + \rho_1(v_i^2 - x_{i2}^2)

    Parameters
    ----------
    w : ndarray or cvxpy.Expression
        Transformed input.
    s : LocalInfo
        Local information.

    Returns
    -------
    ndarray or cvxpy.Expression
        Left-hand side of (8).
    """
    return (
        -2 * s.x2 * w - 2 * s.x2 * s.f_hat - 2 * s.alpha * np.abs(s.x2)
        + s.rho1 * velocity_barrier(s.x2, s.v)
    )


@jittable
def input_bound(w, s: LocalInfo):
    r"""Input bound (9), :math:`|w_i| \le q_i \underline g_i`, as two rows ``>= 0``.

    Parameters
    ----------
    w : ndarray or cvxpy.Expression
        Transformed input.
    s : LocalInfo
        Local information.

    Returns
    -------
    upper, lower : ndarray or cvxpy.Expression
        :math:`q_i g_i - w_i` and :math:`q_i g_i + w_i`.
    """
    return s.w_max - w, s.w_max + w


@jittable
def exponential_position_cbf(w, s: LocalInfo):
    r"""Robust exponential (high-order) position CBF condition (10): ``value >= 0``.

    .. math::

        -2x_{i1}w_i - 2x_{i1}\hat f_i - 2\alpha_i|x_{i1}| - 2x_{i2}^2
        - 2x_{i1}x_{i2}(\rho_2+\rho_3) + \rho_2\rho_3(p_i^2 - x_{i1}^2)

    Parameters
    ----------
    w : ndarray or cvxpy.Expression
        Transformed input.
    s : LocalInfo
        Local information.

    Returns
    -------
    ndarray or cvxpy.Expression
        Left-hand side of (10).
    """
    return (
        -2 * s.x1 * w - 2 * s.x1 * s.f_hat - 2 * s.alpha * np.abs(s.x1) - 2 * s.x2**2
        - 2 * s.x1 * s.x2 * (s.rho2 + s.rho3) + s.rho2 * s.rho3 * position_barrier(s.x1, s.p)
    )


@jittable
def braking_cbf_plus(w, s: LocalInfo):
    r"""Robust braking-distance CBF condition for :math:`h^+` (11): ``value >= 0``.

    For :math:`x_{i2} \ge 0`:

    .. math::

        -\frac{x_{i2}}{\gamma_i}w_i - \frac{x_{i2}}{\gamma_i}\hat f_i
        - \frac{\alpha_i|x_{i2}|}{\gamma_i} - x_{i2} + \rho_4 h^+_{ri}

    and for :math:`x_{i2} < 0` the case without ``w``, :math:`-x_{i2} + \rho_4(p_i - x_{i1})`.
    Writing :math:`x_{i2}^+ = \max(x_{i2}, 0)` in place of :math:`x_{i2}` in the first three
    terms gives both cases in one expression.

    Parameters
    ----------
    w : ndarray or cvxpy.Expression
        Transformed input.
    s : LocalInfo
        Local information.

    Returns
    -------
    ndarray or cvxpy.Expression
        Left-hand side of (11).
    """
    towards = np.maximum(s.x2, 0.0)  # x2 when moving towards +p, else 0
    return (
        -(towards / s.gamma) * w - (towards / s.gamma) * s.f_hat - s.alpha * towards / s.gamma
        - s.x2 + s.rho4 * h_r_plus(s.x1, s.x2, s.p, s.gamma)
    )


@jittable
def braking_cbf_minus(w, s: LocalInfo):
    r"""Robust braking-distance CBF condition for :math:`h^-` (12): ``value >= 0``.

    For :math:`x_{i2} \le 0`:

    .. math::

        -\frac{x_{i2}}{\gamma_i}w_i - \frac{x_{i2}}{\gamma_i}\hat f_i
        - \frac{\alpha_i|x_{i2}|}{\gamma_i} + x_{i2} + \rho_4 h^-_{ri}

    and for :math:`x_{i2} > 0` the case without ``w``, :math:`x_{i2} + \rho_4(p_i + x_{i1})`.

    Parameters
    ----------
    w : ndarray or cvxpy.Expression
        Transformed input.
    s : LocalInfo
        Local information.

    Returns
    -------
    ndarray or cvxpy.Expression
        Left-hand side of (12).
    """
    towards = np.minimum(s.x2, 0.0)  # x2 when moving towards -p, else 0
    return (
        -(towards / s.gamma) * w - (towards / s.gamma) * s.f_hat + s.alpha * towards / s.gamma
        + s.x2 + s.rho4 * h_r_minus(s.x1, s.x2, s.p, s.gamma)
    )


# --------------------------------------------------------------------------- sampled data (§9)
#: The sampled-data barrier brakes with this fraction of the guaranteed deceleration
#: :math:`\gamma_i` [our choice]. At the barrier's boundary full braking then still gains
#: about :math:`10^{-3}\gamma_i` of acceleration over the worst case, so the QP's interval is
#: never empty by a rounding error where the braking bound meets the input bound.
SAMPLED_DECELERATION_FRACTION = 0.999
#: (S3) bounds the worst-case end velocity by :math:`(1 - 10^{-12})\,v_i` [our choice]: the
#: plant's computed velocity and the row's computed bound each carry a few units in the last
#: place of :math:`v_i`, and without a margin a recorded :math:`|x_{i2}|` exceeded
#: :math:`v_i` by such a rounding error (2.7e-15). :math:`10^{-12}` is the relative size
#: below which mathematics §9 already says rounding decides (:math:`\gamma_i\Delta t` well
#: above :math:`10^{-12} v_i`).
SAMPLED_VELOCITY_MARGIN = 1e-12
#: The input row of ``qp2_sd`` is :math:`|w_i| \le (1 - 4u)\,q_i g_i` (:math:`u = 2^{-53}`)
#: [our choice]: then the recorded :math:`u_i = w_i/g_i` is never above :math:`q_i` by a
#: rounding error (without it, 1.8e-15 over on Fig. 4). Four units of rounding cost full
#: braking :math:`4u\,q_i g_i` of deceleration, far inside the :math:`10^{-3}\gamma_i` of
#: :data:`SAMPLED_DECELERATION_FRACTION` unless :math:`\gamma_i < 2\cdot10^{-12} q_i g_i`.
SAMPLED_INPUT_MARGIN = 4 * 2.0**-53


@jittable
def held_motion(x1, x2, acc, dt, half_dt2):
    r"""Return the exact motion over one period of constant acceleration ``acc`` (§9).

    .. math::

        x_1^+ = x_1 + x_2\,\Delta t + a\,\tfrac12\Delta t^2, \qquad x_2^+ = x_2 + a\,\Delta t

    The plant's zero-order-hold update (:func:`safecbf.simulate.plant_step` is this function)
    and the worst-case end state of the sampled-data rows.

    Parameters
    ----------
    x1, x2 : float, ndarray or cvxpy.Expression
        State at the period's start.
    acc : float, ndarray or cvxpy.Expression
        Acceleration held over the period.
    dt, half_dt2 : float
        The period and :math:`\Delta t^2/2`.

    Returns
    -------
    x1, x2
        State at the period's end.
    """
    return x1 + x2 * dt + acc * half_dt2, x2 + acc * dt


@jittable
def max_acceleration(s: LocalInfo):
    r"""Return the largest acceleration, :math:`a^{\max}_i = q_i g_i + \alpha_i + \beta_i`.

    Parameters
    ----------
    s : LocalInfo

    Returns
    -------
    ndarray
    """
    return s.w_max + s.alpha + s.beta


@jittable
def sampled_deceleration(s: LocalInfo):
    r"""Deceleration of the sampled-data barrier, :math:`\gamma^s_i = 0.999\,\gamma_i` (§9).

    Parameters
    ----------
    s : LocalInfo

    Returns
    -------
    ndarray
    """
    return SAMPLED_DECELERATION_FRACTION * s.gamma


@jittable
def sampled_position_bound(s: LocalInfo):
    r"""Position bound at the samples, :math:`\bar p_i = p_i - a^{\max}_i\Delta t^2/8` (§9).

    Between two samples whose positions lie in :math:`[-\bar p_i, \bar p_i]` the position
    bulges out by at most :math:`a^{\max}_i\Delta t^2/8` (a curve whose second derivative is
    at most :math:`a^{\max}_i` in size rises at most that far above its chord), so it stays
    in :math:`[-p_i, p_i]` at every instant.

    Parameters
    ----------
    s : LocalInfo

    Returns
    -------
    ndarray
    """
    return s.p - max_acceleration(s) * s.dt * s.dt / 8


@jittable
def worst_case_end(w, s: LocalInfo, towards):
    r"""End of the held period when the drift pushes as hard as it may towards ``towards * p``.

    The drift takes its extreme :math:`\hat f_i + \alpha_i` (``towards = 1``) or
    :math:`\hat f_i - \alpha_i` (``towards = -1``) for the whole period: that maximises (or
    minimises) both the end position and the end velocity over every drift in the band.

    Parameters
    ----------
    w : float, ndarray or cvxpy.Expression
        Held transformed input.
    s : LocalInfo
    towards : float
        +1.0 or -1.0.

    Returns
    -------
    x1, x2
        The worst-case end state.
    """
    return held_motion(s.x1, s.x2, w + s.f_hat + towards * s.alpha, s.dt, 0.5 * s.dt * s.dt)


@jittable
def sampled_velocity_cbf(w, s: LocalInfo):
    r"""Velocity bound over one held period (§9, (S3)): both values ``>= 0``.

    .. math::

        v^s_i - \big(x_{i2} + (w_i + \hat f_i + \alpha_i)\Delta t\big), \qquad
        v^s_i + \big(x_{i2} + (w_i + \hat f_i - \alpha_i)\Delta t\big)

    with :math:`v^s_i = (1 - 10^{-12})\,v_i` (:data:`SAMPLED_VELOCITY_MARGIN`).

    The velocity is monotone over a period of constant acceleration and lies between its
    two extreme courses, so bounding the ends bounds every instant.

    Parameters
    ----------
    w : float, ndarray or cvxpy.Expression
    s : LocalInfo

    Returns
    -------
    upper, lower
    """
    _, x2_hi = worst_case_end(w, s, 1.0)
    _, x2_lo = worst_case_end(w, s, -1.0)
    v_s = (1.0 - SAMPLED_VELOCITY_MARGIN) * s.v
    return v_s - x2_hi, v_s + x2_lo


@jittable
def sampled_input_bound(w, s: LocalInfo):
    r"""Input bound of ``qp2_sd`` (§9): :math:`|w_i| \le (1 - 4u)\,q_i g_i`, two rows ``>= 0``.

    The bound (9) less :data:`SAMPLED_INPUT_MARGIN`, so that :math:`|w_i/g_i| \le q_i` holds
    for the computed quotient too.

    Parameters
    ----------
    w : float, ndarray or cvxpy.Expression
    s : LocalInfo

    Returns
    -------
    upper, lower
    """
    w_s = (1.0 - SAMPLED_INPUT_MARGIN) * s.w_max
    return w_s - w, w_s + w


@jittable
def sampled_braking_plus(w, s: LocalInfo):
    r"""Braking barrier towards :math:`+p` at the end of the held period (§9, (S1)): ``>= 0``.

    .. math::

        h^+\big(x^{\uparrow}_{i1}(\Delta t),\, x^{\uparrow}_{i2}(\Delta t);\;
        \bar p_i, \gamma^s_i\big)

    :func:`h_r_plus` with the sampled bound :math:`\bar p_i` and deceleration
    :math:`\gamma^s_i`, at the worst-case end state (:func:`worst_case_end`). Concave in
    ``w``, decreasing: its solution set is :math:`w \le` :func:`sampled_braking_plus_bound`.

    Parameters
    ----------
    w : float, ndarray or cvxpy.Expression
    s : LocalInfo

    Returns
    -------
    float, ndarray or cvxpy.Expression (concave)
    """
    x1_hi, x2_hi = worst_case_end(w, s, 1.0)
    return h_r_plus(x1_hi, x2_hi, sampled_position_bound(s), sampled_deceleration(s))


@jittable
def sampled_braking_minus(w, s: LocalInfo):
    r"""Braking barrier towards :math:`-p` at the end of the held period (§9, (S2)): ``>= 0``.

    :func:`h_r_minus` at the worst-case end state towards :math:`-p`. Concave in ``w``,
    increasing: its solution set is :math:`w \ge` :func:`sampled_braking_minus_bound`.

    Parameters
    ----------
    w : float, ndarray or cvxpy.Expression
    s : LocalInfo

    Returns
    -------
    float, ndarray or cvxpy.Expression (concave)
    """
    x1_lo, x2_lo = worst_case_end(w, s, -1.0)
    return h_r_minus(x1_lo, x2_lo, sampled_position_bound(s), sampled_deceleration(s))


@jittable
def braking_end_velocity(room, dt, gamma):
    r"""Largest end velocity :math:`y` of a period that leaves the braking barrier ``>= 0`` (§9).

    Over a period of constant acceleration the position advances by
    :math:`(x_2 + y)\Delta t/2`, so the barrier at the end is
    :math:`R - y\,\Delta t/2 - \max(y, 0)^2/(2\gamma)` with
    :math:`R = \bar p - x_1 - x_2\Delta t/2` (``room``), decreasing in ``y``. Its root is

    .. math::

        y^* = \frac{2R}{\Delta t/2 + \sqrt{\Delta t^2/4 + 2\max(R, 0)/\gamma}}

    (for :math:`R \ge 0` the quadratic's positive root, rationalised; for :math:`R < 0` the
    linear one, :math:`2R/\Delta t`).

    Parameters
    ----------
    room, dt, gamma : float or ndarray

    Returns
    -------
    float or ndarray
    """
    return 2 * room / (dt / 2 + np.sqrt(dt * dt / 4 + 2 * positive_part(room) / gamma))


@jittable
def sampled_braking_plus_bound(s: LocalInfo):
    r"""Return the largest ``w`` that :func:`sampled_braking_plus` allows, in closed form (§9).

    .. math::

        w \le \frac{y^*(R^+) - x_{i2}}{\Delta t} - \hat f_i - \alpha_i, \qquad
        R^+ = \bar p_i - x_{i1} - x_{i2}\Delta t/2

    with :math:`y^*` of :func:`braking_end_velocity`. The difference :math:`y^* - x_{i2}`
    carries a rounding error of about :math:`u\,|x_{i2}|` (:math:`u = 2^{-53}`), so the bound
    is good to about :math:`u\,v_i/\Delta t`; the margin of :data:`SAMPLED_DECELERATION_FRACTION`
    (:math:`10^{-3}\gamma_i`) covers it as long as :math:`\gamma_i\,\Delta t \gg 10^{-12} v_i`
    (mathematics §9).

    Parameters
    ----------
    s : LocalInfo

    Returns
    -------
    ndarray
    """
    room = sampled_position_bound(s) - s.x1 - s.x2 * s.dt / 2
    y = braking_end_velocity(room, s.dt, sampled_deceleration(s))
    return (y - s.x2) / s.dt - s.f_hat - s.alpha


@jittable
def sampled_braking_minus_bound(s: LocalInfo):
    r"""Return the smallest ``w`` :func:`sampled_braking_minus` allows, in closed form (§9).

    The mirror image of :func:`sampled_braking_plus_bound`:

    .. math::

        w \ge \frac{-y^*(R^-) - x_{i2}}{\Delta t} - \hat f_i + \alpha_i, \qquad
        R^- = \bar p_i + x_{i1} + x_{i2}\Delta t/2

    Parameters
    ----------
    s : LocalInfo

    Returns
    -------
    ndarray
    """
    room = sampled_position_bound(s) + s.x1 + s.x2 * s.dt / 2
    y = braking_end_velocity(room, s.dt, sampled_deceleration(s))
    return (-y - s.x2) / s.dt - s.f_hat + s.alpha


def sampling_bound(scenario) -> np.ndarray:
    r"""Return the longest sampling period for which ``qp2_sd`` is guaranteed, per agent (§9).

    .. math::

        \Delta t_i^{\max} = \min\left(\frac{v^s_i}{a^{\max}_i + 2\alpha_i},\;
        \sqrt{\frac{p_i}{a^{\max}_i/8 + a^{\max}_i + \alpha_i
        + (a^{\max}_i + 2\alpha_i)^2/(2\gamma^s_i)}}\right)

    with :math:`a^{\max}_i = q_i g_i + \alpha_i + \beta_i` and
    :math:`\gamma^s_i = 0.999\,(q_i g_i - \alpha_i - \beta_i)`,
    :math:`v^s_i = (1 - 10^{-12})\,v_i`. For
    :math:`\Delta t \le \Delta t_i^{\max}` some ``w`` satisfies every row of ``qp2_sd`` at
    every state of the sampled safe set (the proof is in mathematics §9).

    Parameters
    ----------
    scenario : Scenario

    Returns
    -------
    ndarray, shape (N,)
        The bound of each agent; the team's is the minimum.

    Examples
    --------
    >>> from safecbf.scenarios import paper
    >>> round(float(sampling_bound(paper("fig3")).min()), 3)
    0.353
    """
    sc = scenario
    a_max = sc.w_max + sc.alpha + sc.beta
    gamma_s = SAMPLED_DECELERATION_FRACTION * sc.gamma
    velocity = (1.0 - SAMPLED_VELOCITY_MARGIN) * sc.v / (a_max + 2 * sc.alpha)
    position = np.sqrt(sc.p / (a_max / 8 + a_max + sc.alpha
                               + (a_max + 2 * sc.alpha) ** 2 / (2 * gamma_s)))
    return np.minimum(velocity, position)


def in_sampled_safe_set(s: LocalInfo) -> np.ndarray:
    r"""Whether each state lies in the sampled safe set :math:`S_{\Delta t}` (§9).

    .. math::

        |x_{i2}| \le v_i, \qquad h^+(x_i; \bar p_i, \gamma^s_i) \ge 0, \qquad
        h^-(x_i; \bar p_i, \gamma^s_i) \ge 0

    Parameters
    ----------
    s : LocalInfo

    Returns
    -------
    ndarray of bool
    """
    p_bar, gamma_s = sampled_position_bound(s), sampled_deceleration(s)
    return ((np.abs(s.x2) <= s.v) & (h_r_plus(s.x1, s.x2, p_bar, gamma_s) >= 0)
            & (h_r_minus(s.x1, s.x2, p_bar, gamma_s) >= 0))


# --------------------------------------------------------------------------- Theorem 1
def theorem1_bound(scenario, eps: float | None = None) -> float:
    r"""Theorem 1's ultimate bound on :math:`\|\tilde x\|_2` under the desired dynamics.

    .. math::

        \|\tilde x\|_2 \le c\sqrt{N\bar\lambda/\underline\lambda^3}, \qquad
        c\tanh(c) = k_2 N \kappa \varepsilon / k_1

    (the infimum over the admissible ``c``), with :math:`\bar\lambda,\underline\lambda`
    the extreme eigenvalues of :math:`H = L + A_0`.

    Parameters
    ----------
    scenario : Scenario
        Supplies the graph, ``k1``, ``k2`` and (unless given) ``eps``.
    eps : float, optional
        Overrides ``scenario.eps``.

    Returns
    -------
    float
        The bound.
    """
    eps = scenario.eps if eps is None else float(eps)
    n = scenario.n_agents
    lam = np.linalg.eigvalsh(scenario.H)
    target = scenario.k2 * n * KAPPA * eps / scenario.k1
    # c*tanh(c) is increasing on c >= 0; bisection on [0, target + 1].
    lo, hi = 0.0, target + 1.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid * math.tanh(mid) < target:
            lo = mid
        else:
            hi = mid
    return hi * math.sqrt(n * lam[-1] / lam[0] ** 3)
