r"""The exact solver's fast path: one compiled step, and the whole run in one compiled call.

At every step :class:`~safecbf.control.StepController` needs, for all N agents, the desired
velocity (3), the CLF row (7), the controller's CBF and input rows and the closed-form
solution of mathematics §5 (``reports/mathematics.md``). Done with numpy on arrays of shape
(N,) that is about a hundred small array operations, and for a team of five robots their
fixed cost dominates. This module compiles the same work with Numba, looping over the agents
in machine code: the *step* (one control step, for :class:`~safecbf.control.StepController`)
and the *run* (many steps: consensus errors over the sparse graph, every agent's QP, the
infeasibility policy and the zero-order-hold plant update, written into preallocated arrays;
:func:`safecbf.simulate` calls it once per chunk of steps).

It computes nothing of its own: every number comes from the functions a reader finds in the
paper's order, compiled from the same source,

* :func:`safecbf.constraints.consensus_errors_csr` (§2, over the Laplacian's compressed rows
  :class:`CSR`, into arrays allocated once per call),
  :func:`~safecbf.constraints.desired_velocity` (3),
* :func:`safecbf.constraints.clf_condition` (7) and the controller's rows
  (:func:`safecbf.qp.qp2_rows` and so on), evaluated at ``w = 0`` and ``w = 1`` to get the
  affine coefficients, as :func:`safecbf.qp.build_qp` does with arrays,
* :func:`safecbf.qp.solve_agent_qp`, the closed form that :func:`safecbf.qp.solve_exact`
  also applies (in the run: :func:`safecbf.qp.closed_form` for every agent in one loop of
  arithmetic that the compiler runs on four agents at a time, see :data:`AGENT_QPS`, and
  the rest of :func:`~safecbf.qp.solve_agent_qp` for an agent whose interval looks empty),
  :func:`safecbf.control.fallback_input` and
  :func:`safecbf.control.implied_slack` (the infeasibility policies),
* :func:`safecbf.constraints.held_motion` (the exact zero-order-hold update) and the metric
  accumulators :func:`safecbf.simulate.accumulate_state` and
  :func:`~safecbf.simulate.accumulate_input`.

**No array crosses a compiled call in the per-agent loop.** Numba counts the references of
every array passed to a function it does not inline, two atomic operations per array and
call. So the closed form receives its rows as tuples, and the accumulators are functions of
numbers: the agent's accumulators are read into a tuple, updated, and written back by code
generated here from :data:`~safecbf.simulate.STATE_ROWS` and
:data:`~safecbf.simulate.INPUT_ROWS` (measured with the closed form's allowance computed
only where an interval looks empty: 14 % off fig3's run, 23 % off a ring of 10^4 agents).

**The one-thread run's arrays are distinct.** No array :func:`safecbf.simulate` passes to the
run shares memory with another, and every one the run writes is allocated for the call, so
``run_serial`` is compiled by :class:`DistinctArrays`, which tells the compiler so: its loops
over agents then run four at a time without first comparing the address ranges of every
pair of arrays they touch (only rows of the one accumulator array are still compared).

**Compiled once per machine.** The compiled functions live in a module generated from
:data:`TEMPLATE` into a cache directory (:func:`cache_dir`: ``$SAFECBF_CACHE_DIR``, else
``$XDG_CACHE_HOME/safecbf`` or ``~/.cache/safecbf``) and compiled there with Numba's
``cache=True``. Numba's own cache only notices edits to the file of the function it caches,
not to the functions it calls in other modules (numba/numba#1833), so the generated module's
*name* carries a hash of the source of every function it compiles (:func:`source_key`: the
template, this module, the controller's rows function and, recursively, every function,
constant and global array they reach). An edited family or controller therefore gets a new
module and is compiled afresh; an unchanged one is loaded from disk in a new process. A
cache directory that cannot be written is not an error: the module is then compiled in
memory only.
"""

from __future__ import annotations

import builtins
import hashlib
import importlib.util
import inspect
import os
import re
import sys
import tempfile
import types as pytypes
import warnings
from pathlib import Path
from typing import NamedTuple

import numba
import numpy as np
from numba.core.compiler import Compiler
from numba.core.errors import NumbaError

from . import constraints as C
from .errors import ScenarioError
from .qp import CONTROLLERS, check_controller

__all__ = ["CSR", "PER_AGENT", "SCALARS", "TEMPLATE", "cache_dir", "run_kernels",
           "source_key", "step_kernel"]

#: Rows of the ``per_agent`` argument of a step kernel, shape (7, N).
PER_AGENT = ("p", "v", "w_max", "alpha", "f_hat", "gamma", "beta")
#: Entries of the ``scalars`` argument of a step kernel, shape (10,).
SCALARS = ("k1", "k2", "eps", "lam", "rho1", "rho2", "rho3", "rho4", "slack_weight", "dt")
#: Environment variable that overrides :func:`cache_dir`.
CACHE_ENV = "SAFECBF_CACHE_DIR"


class CSR(NamedTuple):
    """The Laplacian in compressed-row form, as the compiled run receives it.

    :func:`safecbf.constraints.consensus_errors_csr` reads its three arrays; the step-by-step
    path calls the same function (compiled) through
    :func:`~safecbf.constraints.consensus_errors`, so both paths compute the same bits.

    Attributes
    ----------
    indptr, indices, data : ndarray
        scipy's ``csr_array`` fields (the compiled run's ``indptr`` and ``indices`` as
        ``uint64``: no negative-index code in its loop).
    """

    indptr: np.ndarray
    indices: np.ndarray
    data: np.ndarray


class DistinctArrays(Compiler):
    """Numba's compiler for a function whose array arguments are distinct blocks of memory.

    It marks each pointer argument ``noalias`` for LLVM: what one argument's data writes, no
    other argument reads or writes. That is true of the one-thread run, ``run_serial``, as
    :func:`safecbf.simulate` calls it: every array the run writes is allocated for the
    call, and no argument shares memory with another (the test
    ``test_compiled_run_arrays_are_distinct`` checks every call). Without it the
    compiler cannot rule out that, say, ``w`` overlaps ``xa``, so before each loop it runs on
    four agents at a time it compares the address ranges of every pair of arrays the loop
    writes and reads (dozens of comparisons per loop entry, so per step and per block), to
    fall back to one agent at a time if any overlap. The arithmetic, and so every bit of the
    result, is unchanged. Measured in one process alternating the two compilations (wall
    time without / with, median of per-pair ratios): fig3 1.18x, a ring of 20 agents 1.22x,
    of 1000 agents 1.12x. The threaded run does not use it: it gained 1.05x at 10^4 and 10^5
    agents, within the noise. (The rows of one argument, ``acc``, may still be compared: the
    flag says nothing about rows of one array.)
    """

    def __init__(self, typingctx, targetctx, library, args, return_type, flags, locals):
        flags = flags.copy()
        flags.noalias = True
        super().__init__(typingctx, targetctx, library, args, return_type, flags, locals)


# --------------------------------------------------------------------------- the template
#: Source of the generated kernel module. ``ROWS`` (the controller's rows function), ``N_ROWS``
#: and ``CACHE`` are looked up when the module is imported. The run is generated twice, one
#: thread and threads over blocks of agents, with the words of :data:`VERSIONS` replaced.
TEMPLATE = '''\
# Generated by safecbf.kernels; its name carries the hash of every source it compiles.
import numpy as np
from numba import njit, prange, types  # noqa: F401

from safecbf import constraints as C
from safecbf import kernels as _kernels
from safecbf.control import fallback_input, implied_slack
from safecbf.disturbances import band_excess, drift_value
from safecbf.qp import INFEASIBLE, OPTIMAL, closed_form, solve_agent_qp
from safecbf.simulate import (accumulate_input, accumulate_state, note_first_infeasible,
                              plant_step)

_SPEC = _kernels._PENDING[__name__]
ROWS, N_ROWS, CACHE = _SPEC.rows, _SPEC.n_rows, _SPEC.cache
RAISE = 2
ERRORS = "numpy"  # no division here can be by zero, and a check per division would stop
#                   the compiler running AGENT_QPS's loop on several agents at once


_V = types.Array(types.float64, 1, "C", readonly=True)
_M = types.Array(types.float64, 2, "C", readonly=True)


STEP_SIGNATURE = (_V, _V, _V, _V, _M, _V)


def _step(xi, xi_dot, xa, xb, per_agent, scalars):
    n = xa.shape[0]
    clf_a, clf_b = np.empty(n), np.empty(n)
    a, b = np.empty((N_ROWS, n)), np.empty((N_ROWS, n))
    w, delta, lower, upper = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    status = np.empty(n, dtype=np.int8)
    col_a, col_b = np.empty(N_ROWS), np.empty(N_ROWS)
    for i in range(n):
        AGENT_QP
        clf_a[i], clf_b[i], w[i], delta[i], lower[i], upper[i] = clf_ai, clf_bi, wi, di, lo, up
        for r in range(N_ROWS):
            a[r, i], b[r, i] = col_a[r], col_b[r]
        status[i] = OPTIMAL if ok else INFEASIBLE
    return clf_a, clf_b, a, b, w, delta, status, lower, upper


step = njit(cache=CACHE, error_model=ERRORS)(_step)


@njit(cache=CACHE, error_model=ERRORS)
def rows_at(x1s, x2s, lead, lead_vel, csr, a0, per_agent, scalars):
    """Rows and intervals at recorded samples (the run's own computation, bit for bit)."""
    m, n = x1s.shape[0], x1s.shape[1]
    a_out, b_out = np.empty((m, N_ROWS, n)), np.empty((m, N_ROWS, n))
    lower, upper = np.empty((m, n)), np.empty((m, n))
    col_a, col_b = np.empty(N_ROWS), np.empty(N_ROWS)
    xi, xi_dot = np.empty(n), np.empty(n)
    for k in range(m):
        xa, xb = x1s[k], x2s[k]
        C.consensus_errors_csr(csr.indptr, csr.indices, csr.data, a0, xa, xb, lead[k],
                               lead_vel[k], xi, xi_dot)
        for i in range(n):
            AGENT_QP
            lower[k, i], upper[k, i] = lo, up
            for r in range(N_ROWS):
                a_out[k, r, i], b_out[k, r, i] = col_a[r], col_b[r]
    return a_out, b_out, lower, upper


def _run(k0, k1, every, policy, n_blocks, xa, xb, lead_pos, used_vel, csr, a0, per_agent,
         scalars, gain, dkind, dparams, dtable, dhold, drift_now, band, g, q, dt, half_dt2,
         rec_x1, rec_x2, rec_w, rec_delta,
         rec_status, full, rec_lower, rec_upper, rec_a, rec_b, w, delta, status, lower,
         upper, acc, first, series, progress):
    n = xa.shape[0]
    p, v, w_max, gamma = per_agent[0], per_agent[1], per_agent[2], per_agent[5]
    cols = np.empty((n_blocks, 2, N_ROWS))  # each block's rows (scratch)
    SCRATCH_OF_RUN
    bounds = np.empty(n_blocks + 1, dtype=np.int64)  # block blk: agents bounds[blk] and on
    for blk in range(n_blocks + 1):
        bounds[blk] = blk * n // n_blocks
    xi, xi_dot = np.empty(n), np.empty(n)  # written in place every step
    settled = np.empty(n, dtype=np.bool_)  # AGENT_QPS found agent i's QP feasible
    keep = rec_x1.shape[0] > 0  # record="summary" passes empty records
    # sample j = k // every and phase = k - j * every, counted rather than divided each step
    j = k0 // every
    phase = k0 - j * every
    for k in range(k0, k1):
        x01 = lead_pos[k]
        if dkind != 0:  # a disturbance: evaluated at the sample, held, checked in its band
            t_k = k * dt
            for i in range(n):
                d_i = drift_value(dkind, dparams, dtable, dhold, i, t_k, xa[i], xb[i])
                drift_now[i] = d_i
                if not band_excess(d_i, per_agent[4, i], per_agent[3, i]) <= 0.0:
                    band[0] = i
                    progress[0] = k
                    return k
        last_of_sample = phase + 1 == every
        j_next = j + 1 if last_of_sample else j
        record_step = keep and phase == 0
        record_next = keep and last_of_sample
        record_rows = full and record_step
        C.consensus_errors_csr(csr.indptr, csr.indices, csr.data, a0, xa, xb, x01, used_vel[k],
                               xi, xi_dot)
        for blk in RANGE(n_blocks):
            SCRATCH_OF_BLOCK
            AGENT_STATES(bounds[blk], bounds[blk + 1])
            AGENT_QPS(bounds[blk], bounds[blk + 1])
            for i in range(bounds[blk], bounds[blk + 1]):
                ok = settled[i]
                if not ok or record_rows:  # alone: the same functions, and what else it needs
                    AGENT_QP
                    lower[i], upper[i] = lo, up
                    if not ok and policy != RAISE:
                        wi = fallback_input(policy, lo, up, xb[i], w_max[i])
                        di = implied_slack(clf_ai, clf_bi, wi)
                    w[i], delta[i] = wi, di
                    if record_rows:
                        for r in range(N_ROWS):
                            rec_a[j, r, i] = col_a[r]
                            rec_b[j, r, i] = col_b[r]
                status[i] = OPTIMAL if ok else INFEASIBLE
            if policy != RAISE:  # apply at once: one parallel region per step
                APPLY_AGENTS(bounds[blk], bounds[blk + 1])
        total_leader, total_reach, all_optimal = 0.0, 0.0, True
        for i in range(n):
            total_leader += acc[18, i]
            total_reach += acc[19, i]
            all_optimal = all_optimal and status[i] == OPTIMAL
        series[0, k], series[1, k] = total_leader, total_reach
        progress[1] = k
        if policy == RAISE:  # apply only once every agent is known to be feasible
            for i in range(n):
                if status[i] != OPTIMAL:
                    progress[0] = k
                    return k
        for blk in RANGE(n_blocks if policy == RAISE else 0):
            APPLY_AGENTS(bounds[blk], bounds[blk + 1])
        if not all_optimal and first[0] < 0:  # a call with arrays costs, so only when it acts
            note_first_infeasible(k, status, acc, first)
        progress[0] = k + 1
        phase += 1
        if phase == every:
            phase, j = 0, j + 1
    return k1


run_serial = njit(cache=CACHE, error_model=ERRORS, pipeline_class=_kernels.DistinctArrays)(_run)


@njit(cache=CACHE, error_model=ERRORS, pipeline_class=_kernels.DistinctArrays)
def mathematics_only(k0, k1, xa, xb, lead_pos, used_vel, csr, a0, per_agent, scalars, gain,
                     drift_now, dt, half_dt2):
    """Steps k0 to k1 - 1 of the mathematics alone, in place on ``xa``, ``xb`` (the bench's floor).

    What every step of the run must compute, one thread, in the run's own loops and
    compiled as ``run_serial`` is (no argument shares memory with another): the consensus
    errors, then AGENT_QPS ((3), the CLF and controller rows, the closed form) and the plant
    update of every agent. Nothing else: no metrics, records, statuses, rounding allowance or
    infeasibility policy (an agent whose interval looks empty gets the closed form's clamped
    input). Returns how many agent-steps looked feasible. Where every one does, and the
    drift is constant, ``xa`` and ``xb`` end as the run's states.
    """
    n = xa.shape[0]
    xi, xi_dot = np.empty(n), np.empty(n)
    w, delta, lower, upper = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    settled = np.empty(n, dtype=np.bool_)
    feasible = 0
    for k in range(k0, k1):
        C.consensus_errors_csr(csr.indptr, csr.indices, csr.data, a0, xa, xb, lead_pos[k],
                               used_vel[k], xi, xi_dot)
        AGENT_QPS(0, n)
        for i in range(np.uint64(0), np.uint64(n)):
            PLANT_STEP
            feasible += settled[i]
    return feasible


@njit(cache=CACHE, error_model=ERRORS)
def sample_metrics(k, xa, xb, x01, p, v, gamma, acc, series):
    """Accumulate sample ``k``'s state into ``acc`` and ``series`` (the step-by-step path)."""
    total_leader, total_reach = 0.0, 0.0
    for i in range(xa.shape[0]):
        ACCUMULATE_STATE(xa[i], xb[i], x01, p[i], v[i], gamma[i])
        total_leader += acc[18, i]
        total_reach += acc[19, i]
    series[0, k], series[1, k] = total_leader, total_reach


@njit(cache=CACHE, error_model=ERRORS)
def input_metrics(k, w, status, g, q, x1_old, x2_old, x2_new, accel, p, acc, first):
    """Accumulate step ``k``'s inputs into ``acc`` and ``first`` (the step-by-step path)."""
    n = w.shape[0]
    for i in range(n):
        ACCUMULATE_INPUT(w[i], status[i], g[i], q[i], x1_old[i], x2_old[i], x2_new[i],
                         accel[i], p[i])
    note_first_infeasible(k, status, acc, first)
'''


#: Code the template's line ``AGENT_QP`` stands for, pasted there (at the line's indentation)
#: when the module is generated, as are :data:`AGENT_QPS`, :data:`AGENT_STATES` and
#: :data:`APPLY_AGENTS`; ``AGENT_QP`` and :data:`AGENT_QPS` share ``STEP_SCALARS`` and
#: ``AGENT_ROWS``. It was a function inlined by Numba (``inline="always"``); pasted
#: text compiles to the same arithmetic without the reference counting Numba adds, per
#: agent, for every array such a function receives, as for every array passed to a call it
#: does not inline (measured on fig3: the run took 4x longer).
SNIPPETS = {
    # the scenario's scalars in locals of their own, read once per loop (SCALARS' order)
    "STEP_SCALARS": """\
sk1, sk2, seps, slam = scalars[0], scalars[1], scalars[2], scalars[3]
sr1, sr2, sr3, sr4, sc, sdt = scalars[4], scalars[5], scalars[6], scalars[7], scalars[8], scalars[9]
""",
    # agent i's local information and its QP's coefficients: (3), the CLF row (7), the
    # controller's rows at w = 0 (at0, their b) and their slopes in w (at_a, their a). Reads
    # i, xi, xi_dot, xa, xb, per_agent and the locals of STEP_SCALARS.
    "AGENT_ROWS": """\
x_d2, xdot_d2 = C.desired_velocity(xi[i], xi_dot[i], sk1, sk2, seps)
s = C.LocalInfo(xa[i], xb[i], x_d2, xdot_d2, per_agent[0, i], per_agent[1, i],
                per_agent[2, i], per_agent[3, i], per_agent[4, i], per_agent[5, i],
                slam, sr1, sr2, sr3, sr4, per_agent[6, i], sdt)
clf_bi = C.clf_condition(0.0, s)
clf_ai = C.clf_condition(1.0, s) - clf_bi
at0 = ROWS(0.0, s)
at_a = C.tuple_difference(ROWS(1.0, s), at0)
""",
    # agent i's input w[i] applied to the plant over one period (the exact zero-order hold,
    # :func:`~safecbf.simulate.plant_step`): xa[i], xb[i] updated, x1_old, x2_old, x2_new
    # and accel kept for the metrics
    "PLANT_STEP": """\
x1_old, x2_old = xa[i], xb[i]
accel = gain[i] * w[i] + drift_now[i]
x1_new, x2_new = plant_step(x1_old, x2_old, accel, dt, half_dt2)
xa[i], xb[i] = x1_new, x2_new
""",
    # agent i's QP alone: AGENT_ROWS and the closed form with its rounding allowance.
    # Writes col_a, col_b (the rows' a and b) and clf_ai, clf_bi, wi, di, ok, lo, up.
    "AGENT_QP": """\
STEP_SCALARS
AGENT_ROWS
for r in range(N_ROWS):
    col_b[r] = at0[r]
    col_a[r] = at_a[r]
wi, di, ok, lo, up, _ = solve_agent_qp(clf_ai, clf_bi, at_a, at0, sc)
""",
}


def _accumulate(function: str, rows: tuple, prefix: str, args: str) -> str:
    """Return the code of ``ACCUMULATE_STATE(args)`` or ``ACCUMULATE_INPUT(args)``.

    Agent i's accumulators of ``rows`` are read into a tuple, updated by ``function``
    (numbers in, numbers out, so that no array crosses a compiled call) and written back.
    """
    read = ", ".join(f"acc[{r}, i]" for r in rows)
    lines = [f"{prefix}_old = ({read})\n", f"{prefix}_new = {function}({prefix}_old, {args})\n"]
    lines += [f"acc[{r}, i] = {prefix}_new[{k}]\n" for k, r in enumerate(rows)]
    return "".join(lines)


#: ``AGENT_STATES(lo, hi)``: the metric accumulators of agents lo to hi - 1 at the step's
#: sample (:func:`~safecbf.simulate.accumulate_state`), in a loop of arithmetic alone. With
#: each accumulator a row of consecutive agents (:func:`~safecbf.simulate.new_accumulators`)
#: the compiler runs it, like :data:`AGENT_QPS`, on four agents at a time.
AGENT_STATES = """\
for i in range(np.uint64(LO), np.uint64(HI)):  # unsigned: no negative-index code
    ACCUMULATE_STATE(xa[i], xb[i], x01, p[i], v[i], gamma[i])
"""

#: ``APPLY_AGENTS(lo, hi)``: agents lo to hi - 1 record their step (loops that copy), apply
#: their inputs to the plant (:func:`~safecbf.simulate.plant_step`, the exact zero-order
#: hold) and fold them into the metrics (:func:`~safecbf.simulate.accumulate_input`). That
#: loop ran one agent at a time, for it touches too many arrays for the compiler to check at
#: run time that none overlaps another (LLVM's limit: 8 checks); with
#: :class:`DistinctArrays` only the rows of ``acc`` are left to compare, and the one-thread
#: run has it four agents at a time too (from 12 agents on: a team of five runs one at a
#: time). Measured with
#: :data:`AGENT_STATES` against one loop doing all of it per agent and accumulators stored
#: agent by agent (ns per agent-step, fastest of 3-4 interleaved processes on a noisy
#: machine): a ring of 10^5 agents, summary, 91-117 -> 68-85; of 10^4, states, 94-124 ->
#: 81-105; fig3 159-304 -> 157-320 (no difference that the noise lets through).
APPLY_AGENTS = """\
if record_step:
    for i in range(np.uint64(LO), np.uint64(HI)):
        rec_w[j, i], rec_delta[j, i], rec_status[j, i] = w[i], delta[i], status[i]
    if full:
        for i in range(np.uint64(LO), np.uint64(HI)):
            rec_lower[j, i], rec_upper[j, i] = lower[i], upper[i]
for i in range(np.uint64(LO), np.uint64(HI)):
    PLANT_STEP
    ACCUMULATE_INPUT(w[i], status[i], g[i], q[i], x1_old, x2_old, x2_new, accel, p[i])
if record_next:
    for i in range(np.uint64(LO), np.uint64(HI)):
        rec_x1[j_next, i], rec_x2[j_next, i] = xa[i], xb[i]
"""


#: ``AGENT_QPS(lo, hi)``: the QPs of agents lo to hi - 1 in one loop of arithmetic alone,
#: which the compiler runs on four agents at a time: (3) with safecbf's own
#: :func:`~safecbf.constraints.tanh`, the rows, and the closed form without its rounding
#: allowance (:func:`~safecbf.qp.closed_form`). An agent whose interval looks empty
#: (``settled`` False) is solved again alone by ``AGENT_QP``, allowance and policy included:
#: the same functions, so the same bits. Measured against the loop that solved each agent
#: alone: fig3 322 -> 256 ns per agent-step, a ring of 10^3 agents 239 -> 177 ns.
AGENT_QPS = """\
STEP_SCALARS
for i in range(np.uint64(LO), np.uint64(HI)):  # unsigned: no negative-index code
    AGENT_ROWS
    wi, di, oki, _, lo, up, _ = closed_form(clf_ai, clf_bi, at_a, at0, sc)
    w[i], delta[i], lower[i], upper[i] = wi, di, lo, up
    settled[i] = oki  # else agent i's QP is solved again alone, allowance and policy
"""


def _macro(line: str) -> str | None:
    from .simulate import INPUT_ROWS, STATE_ROWS

    text = line.strip()
    for name, code in (("AGENT_QPS(", AGENT_QPS), ("AGENT_STATES(", AGENT_STATES),
                       ("APPLY_AGENTS(", APPLY_AGENTS)):
        if text.startswith(name) and text.endswith(")"):
            args = [part.strip() for part in text[len(name):-1].split(",")]
            if len(args) != 2 or not all(args):
                raise ValueError(f"kernel template: {text!r}, expected {name}lo, hi)")
            code = re.sub(r"\bLO\b", args[0], code)
            return re.sub(r"\bHI\b", args[1], code)
    for name, function, rows, prefix in (
            ("ACCUMULATE_STATE(", "accumulate_state", STATE_ROWS, "st"),
            ("ACCUMULATE_INPUT(", "accumulate_input", INPUT_ROWS, "inp")):
        if text.startswith(name) and text.endswith(")"):
            return _accumulate(function, rows, prefix, text[len(name):-1])
    return SNIPPETS.get(text)


def _expand(text: str) -> str:
    """Replace each snippet line (:data:`SNIPPETS`, the block and accumulator lines) by its code.

    ``AGENT_QPS(lo, hi)``, ``AGENT_STATES(lo, hi)`` and ``APPLY_AGENTS(lo, hi)`` become
    :data:`AGENT_QPS`, :data:`AGENT_STATES` and :data:`APPLY_AGENTS` with ``LO`` and ``HI``
    replaced; ``ACCUMULATE_STATE(...)`` and ``ACCUMULATE_INPUT(...)`` lines become the code
    of :func:`_accumulate`. The replacement is indented as the line it replaces.
    """
    out = []
    lines = iter(text.splitlines(keepends=True))
    for line in lines:
        while line.lstrip().startswith("ACCUMULATE_") and line.count("(") > line.count(")"):
            line = line.rstrip() + " " + next(lines).strip() + "\n"  # a call over lines
        snippet = _macro(line)
        if snippet is None:
            out.append(line)
            continue
        indent = line[: len(line) - len(line.lstrip())]
        out.extend(indent + part if part.strip() else part
                   for part in _expand(snippet).splitlines(keepends=True))
    return "".join(out)


class _Spec(NamedTuple):
    rows: object
    n_rows: int
    cache: bool


#: Generated modules being imported: module name -> what they compile.
_PENDING: dict[str, _Spec] = {}
_LOADED: dict[tuple, pytypes.ModuleType] = {}


def cache_dir() -> Path:
    r"""Directory of the generated kernel modules and Numba's cache of their compiled code.

    Returns
    -------
    Path
        ``$SAFECBF_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/safecbf`` (``~/.cache/safecbf``
        when that is unset; ``%LOCALAPPDATA%\\safecbf`` on Windows).
    """
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV]).expanduser()
    if sys.platform == "win32" and os.environ.get("LOCALAPPDATA"):
        return Path(os.environ["LOCALAPPDATA"]) / "safecbf"
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base).expanduser() / "safecbf"


# --------------------------------------------------------------------------- source key
def _code_names(code, out: set) -> None:
    out.update(code.co_names)
    for const in code.co_consts:
        if isinstance(const, pytypes.CodeType):
            _code_names(const, out)


def _code_text(code) -> str:
    parts = [code.co_code.hex(), repr(code.co_names)]
    for const in code.co_consts:
        parts.append(_code_text(const) if isinstance(const, pytypes.CodeType) else repr(const))
    return "|".join(parts)


def _collect(obj, seen: set, out: list) -> None:
    """Append the source of ``obj`` and of every function and constant it reaches."""
    fn = getattr(obj, "py_func", obj)  # a Numba dispatcher: its Python function
    if isinstance(fn, type):
        if id(fn) not in seen:
            seen.add(id(fn))
            try:
                out.append(f"class {fn.__module__}.{fn.__qualname__}\n{inspect.getsource(fn)}")
            except (OSError, TypeError):
                out.append(f"class {fn.__module__}.{fn.__qualname__} {getattr(fn, '_fields', '')}")
        return
    if not isinstance(fn, pytypes.FunctionType) or id(fn) in seen:
        return
    seen.add(id(fn))
    try:
        src = inspect.getsource(fn)
    except (OSError, TypeError):  # defined where no source survives: its bytecode
        src = _code_text(fn.__code__)
    out.append(f"def {fn.__module__}.{fn.__qualname__}\n{src}")
    names: set = set()
    _code_names(fn.__code__, names)
    env = fn.__globals__
    for cell in fn.__closure__ or ():
        try:
            _reach(cell.cell_contents, "<closure>", names, seen, out)
        except ValueError:  # an empty cell
            pass
    for name in sorted(names):
        if name in env:
            _reach(env[name], name, names, seen, out)
        elif not hasattr(builtins, name):
            out.append(f"unresolved {name}")


def _reach(value, name, names, seen, out) -> None:
    if isinstance(value, pytypes.ModuleType):
        for attr in sorted(names):
            if hasattr(value, attr):
                _reach(getattr(value, attr), f"{value.__name__}.{attr}", (), seen, out)
    elif isinstance(value, bool | int | float | complex | str | np.generic):
        out.append(f"{name} = {value!r}")
    elif isinstance(value, tuple):  # item by item: a repr would shorten arrays and print
        out.append(f"{name} = {type(value).__qualname__} of {len(value)}")  # addresses
        for k, item in enumerate(value):
            _reach(item, f"{name}[{k}]", names, seen, out)
    elif isinstance(value, np.ndarray):  # Numba compiles a global array in as a constant
        data = hashlib.sha256(np.ascontiguousarray(value).tobytes()).hexdigest()
        out.append(f"{name} = array {value.dtype!r} {value.shape} {data}")
    elif callable(value):
        _collect(value, seen, out)
    else:
        out.append(f"{name}: {type(value).__module__}.{type(value).__qualname__}")


def source_key(rows, module_text: str | None = None) -> str:
    """Hash of the source of every function the kernel module for ``rows`` compiles.

    The template, the module generated from it (the accumulator code of
    :data:`~safecbf.simulate.STATE_ROWS` and :data:`~safecbf.simulate.INPUT_ROWS` included),
    this module's source, and, recursively from the controller's rows function
    and the shared functions the template calls, every function, class and constant reached
    through their globals (a function without source counts by its bytecode; a global
    array, which Numba compiles in as a constant, by its dtype, shape and bytes), together
    with the versions of Python, numpy and Numba.

    Parameters
    ----------
    rows : callable
        The controller's rows function.
    module_text : str, optional
        The generated module's text, if already made (:func:`_module_source`).

    Returns
    -------
    str
        24 hexadecimal digits.
    """
    import importlib

    control, qp, simulate, dist = (importlib.import_module(f"safecbf.{m}")
                                   for m in ("control", "qp", "simulate", "disturbances"))
    # the whole of constraints.py too: its compiled primitives (positive_part's Numba
    # implementation) are registered there and reached by no function's globals
    text = _module_source() if module_text is None else module_text
    out = [TEMPLATE, text, Path(__file__).read_text(), Path(C.__file__).read_text(),
           sys.version, np.__version__, numba.__version__]
    seen: set = set()
    roots = (rows, C.consensus_errors_csr, C.desired_velocity, C.clf_condition, C.LocalInfo,
             C.tuple_difference, qp.closed_form, qp.solve_agent_qp, qp.within_allowance,
             control.fallback_input, control.implied_slack,
             simulate.plant_step, simulate.accumulate_state, simulate.accumulate_input,
             simulate.note_first_infeasible, dist.drift_value, dist.band_excess)
    for fn in roots:
        _collect(fn, seen, out)
    return hashlib.sha256("\n\0".join(out).encode()).hexdigest()[:24]


# --------------------------------------------------------------------------- generation
#: The words of the template's run replaced in each of its two versions: one thread (the
#: only block's scratch taken once per call, not once per step: each array view costs two
#: atomic reference counts) and threads over blocks of agents (each block its own scratch).
VERSIONS = {
    "serial": {"RANGE(": "range(", "SCRATCH_OF_RUN": "col_a, col_b = cols[0, 0], cols[0, 1]",
               "SCRATCH_OF_BLOCK": "pass"},
    "threads": {"RANGE(": "prange(", "SCRATCH_OF_RUN": "pass",
                "SCRATCH_OF_BLOCK": "col_a, col_b = cols[blk, 0], cols[blk, 1]"},
}


def _version(text: str, name: str) -> str:
    for word, replacement in VERSIONS[name].items():
        text = text.replace(word, replacement)
    return text


def _module_source() -> str:
    parallel = TEMPLATE.split("def _run(", 1)[1].split("\nrun_serial", 1)[0]
    parallel = "def _run_threads(" + _expand(_version(parallel, "threads"))
    text = _version(TEMPLATE, "serial")
    return _expand(text + "\n\n" + parallel + "\nrun_parallel = njit(cache=CACHE, parallel=True, "
                   "error_model=ERRORS)(_run_threads)\n")


def _write(directory: Path, name: str, text: str) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"{name}.py"
    if path.is_file() and path.read_text() == text:
        return path
    tmp = directory / f".{name}.{os.getpid()}.tmp"
    tmp.write_text(text)
    os.replace(tmp, path)
    return path


def _import(path: Path, name: str, spec: _Spec) -> pytypes.ModuleType:
    _PENDING[name] = spec
    try:
        module_spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(module_spec)
        sys.modules[name] = module
        try:
            module_spec.loader.exec_module(module)
        except BaseException:
            sys.modules.pop(name, None)
            raise
        return module
    finally:
        _PENDING.pop(name, None)


def _load(rows, n_rows: int, controller: str) -> pytypes.ModuleType:
    text = _module_source()
    key = source_key(rows, text)
    safe = "".join(ch if ch.isalnum() else "_" for ch in controller)[:32]
    name = f"safecbf_kernel_{safe}_{key}"
    if name in sys.modules:
        return sys.modules[name]
    try:
        path = _write(cache_dir(), name, text)
        return _import(path, name, _Spec(rows, n_rows, True))
    except NumbaError:
        raise
    except (OSError, RuntimeError) as exc:  # cache not writable: compile in memory only
        warnings.warn(f"safecbf: cannot use the kernel cache in {cache_dir()} ({exc}); "
                      f"compiling without a disk cache (set {CACHE_ENV} to a writable "
                      "directory to keep compiled code between processes)", stacklevel=4)
        path = _write(Path(tempfile.mkdtemp(prefix="safecbf-kernel-")), name, text)
        return _import(path, name, _Spec(rows, n_rows, False))


def _module(controller: str) -> pytypes.ModuleType:
    ctrl = CONTROLLERS[check_controller(controller)]
    cache_key = (ctrl.rows, len(ctrl.row_names))
    mod = _LOADED.get(cache_key)
    if mod is not None:
        return mod
    try:
        mod = _load(ctrl.rows, len(ctrl.row_names), controller)
    except NumbaError as exc:
        raise _cannot_compile(controller, exc) from exc
    _LOADED[cache_key] = mod
    return mod


def _cannot_compile(controller: str, exc: Exception) -> ScenarioError:
    rows = CONTROLLERS[controller].rows
    said = str(exc).strip().splitlines()
    return ScenarioError(
        f"controller {controller!r}: its rows function {rows.__name__!r} cannot be "
        "compiled for the exact solver; decorate it, and every function it calls, with "
        "safecbf.constraints.jittable and use only operations Numba supports, or use "
        f"solver='clarabel' (Numba: {' '.join(said[:2])})", parameter="controller")


def step_kernel(controller: str):
    r"""Return the compiled step of ``controller``: local information in, all QPs solved.

    .. math::

        \xi_i, \dot\xi_i \;\mapsto\; x^d_{i2}, \dot x^d_{i2} \;\mapsto\;
        (a^{\rm clf}_i, b^{\rm clf}_i, a_{ki}, b_{ki}) \;\mapsto\; (w_i^*, \delta_i^*)

    Parameters
    ----------
    controller : str
        A key of :data:`~safecbf.qp.CONTROLLERS`: the paper's ``"clf"``, ``"qp1"``,
        ``"qp2"``, or a controller you added there.

    Returns
    -------
    callable
        ``step(xi, xi_dot, x1, x2, per_agent, scalars)``, all C-contiguous float64 arrays:
        ``xi, xi_dot, x1, x2`` of shape (N,), ``per_agent`` of shape (7, N) (rows
        :data:`PER_AGENT`) and ``scalars`` of shape (10,) (:data:`SCALARS`). It returns
        ``clf_a, clf_b`` (N,), ``a, b`` (R, N), ``w, delta`` (N,), ``status`` (N,) int8 and
        ``lower, upper`` (N,).

    Raises
    ------
    ScenarioError
        If the controller's rows function cannot be compiled (not marked
        :func:`~safecbf.constraints.jittable`, or using what Numba does not support).
    """
    mod = _module(controller)
    if not mod.step.signatures:
        try:  # compile now (or load from the disk cache), before any step is timed
            mod.step.compile(mod.STEP_SIGNATURE)
        except NumbaError as exc:
            raise _cannot_compile(controller, exc) from exc
        mod.step.disable_compile()  # one compiled version serves every caller
    return mod.step


def run_kernels(controller: str) -> pytypes.ModuleType:
    """Return the generated module of ``controller``'s compiled run.

    Parameters
    ----------
    controller : str
        A key of :data:`~safecbf.qp.CONTROLLERS`.

    Returns
    -------
    module
        With ``run_serial`` and ``run_parallel`` (the time loop, one thread or threads over
        blocks of agents; compiled on first call, or loaded from the disk cache; no array
        passed to ``run_serial`` may share memory with another, see
        :class:`DistinctArrays`: :func:`safecbf.simulate` is the caller that keeps this),
        ``rows_at`` (rows and intervals at given states, bit for bit the run's),
        ``mathematics_only`` (the run's mathematics without metrics, records or policy:
        the benchmark's floor, :func:`safecbf.bench.mathematics_floor`) and ``step`` (see
        :func:`step_kernel`).

    Raises
    ------
    ScenarioError
        If the controller's rows function cannot be compiled.
    """
    return _module(controller)
