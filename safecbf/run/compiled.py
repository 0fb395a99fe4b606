r"""The compiled run: many steps of the whole team in one call, from the same functions as one step.

:func:`safecbf.run.driver.simulate` calls it once per chunk of steps: consensus errors over
the sparse graph, every agent's QP, the infeasibility policy and the zero-order-hold plant
update, written into preallocated arrays, with the metrics accumulated as it goes. It
computes nothing of its own: every number comes from the functions a reader finds in the
paper's order, compiled from the same source,

* :func:`safecbf.model.constraints.consensus_errors_csr` (§2, over the Laplacian's
  compressed rows :class:`CSR`, into arrays allocated once per call),
* an agent's rows and QP, the snippets of the compiled step
  (:data:`safecbf.control.compiled.SNIPPETS`); for all agents at once,
  :func:`safecbf.control.exact.closed_form` in one loop of arithmetic that the compiler
  runs on four agents at a time (:data:`AGENT_QPS`), and the rest of
  :func:`~safecbf.control.exact.solve_agent_qp` for an agent whose interval looks empty,
* :func:`safecbf.control.policies.fallback_input` and
  :func:`~safecbf.control.policies.implied_slack` (the infeasibility policies),
* :func:`safecbf.model.constraints.held_motion` (the exact zero-order-hold update) and the
  metric accumulators :func:`safecbf.run.metrics.accumulate_state` and
  :func:`~safecbf.run.metrics.accumulate_input`.

**No array crosses a compiled call in the per-agent loop.** Numba counts the references of
every array passed to a function it does not inline, two atomic operations per array and
call. So the closed form receives its rows as tuples, and the accumulators are functions of
numbers: the agent's accumulators are read into a tuple, updated, and written back by code
generated here from :data:`~safecbf.run.metrics.STATE_ROWS` and
:data:`~safecbf.run.metrics.INPUT_ROWS` (measured with the closed form's allowance computed
only where an interval looks empty: 14 % off fig3's run, 23 % off a ring of 10^4 agents).

**The one-thread run's arrays are distinct.** No array :func:`~safecbf.run.driver.simulate`
passes to the run shares memory with another, and every one the run writes is allocated for
the call, so ``run_serial`` is compiled by :class:`DistinctArrays`, which tells the compiler
so: its loops over agents then run four at a time without first comparing the address ranges
of every pair of arrays they touch (only rows of the one accumulator array are still compared).

The module is generated from :data:`RUN_TEMPLATE` and cached by
:mod:`safecbf.control.codegen`; ``python -m safecbf kernel --show CONTROLLER`` prints it.
"""

from __future__ import annotations

import types as pytypes
from typing import NamedTuple

import numpy as np
from numba.core.compiler import Compiler
from numba.core.errors import NumbaError

from ..control import codegen, compiled, policies
from ..control.rows import CONTROLLERS, check_controller
from ..control.step import canonical_laplacian
from ..model import constraints as C
from ..model import disturbances
from ..model.scenario import Scenario
from . import metrics
from .metrics import INPUT_ROWS, STATE_ROWS

__all__ = ["CSR", "RUN_TEMPLATE", "DistinctArrays", "check_cache", "kernel_constants",
           "module_text", "run_kernels"]


class CSR(NamedTuple):
    """The Laplacian in compressed-row form, as the compiled run receives it.

    :func:`safecbf.model.constraints.consensus_errors_csr` reads its three arrays; the step-by-step
    path calls the same function (compiled) through
    :func:`~safecbf.model.constraints.consensus_errors`, so both paths compute the same bits.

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
#: The run module's code after :data:`~safecbf.control.compiled.HEADER`. ``_run`` is generated
#: twice, one thread and threads over blocks of agents, with the words of :data:`VERSIONS`
#: replaced.
RUN_TEMPLATE = '''\
from safecbf.model.disturbances import band_excess, drift_value
from safecbf.run import compiled as _compiled
from safecbf.run.metrics import accumulate_input, accumulate_state, note_first_infeasible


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


run_serial = njit(cache=CACHE, error_model=ERRORS, pipeline_class=_compiled.DistinctArrays)(_run)


@njit(cache=CACHE, error_model=ERRORS, pipeline_class=_compiled.DistinctArrays)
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


def _accumulate(function: str, rows: tuple, prefix: str, args: str) -> str:
    """Return the code of ``ACCUMULATE_STATE(args)`` or ``ACCUMULATE_INPUT(args)``.

    Agent i's accumulators of ``rows`` are read into a tuple, updated by ``function``
    (numbers in, numbers out, so that no array crosses a compiled call) and written back.
    """
    read = ", ".join(f"acc[{r}, i]" for r in rows)
    lines = [f"{prefix}_old = ({read})\n", f"{prefix}_new = {function}({prefix}_old, {args})\n"]
    lines += [f"acc[{r}, i] = {prefix}_new[{k}]\n" for k, r in enumerate(rows)]
    return "".join(lines)


#: The compiled run's snippets besides the step's (:data:`safecbf.control.compiled.SNIPPETS`):
#: agent i's input w[i] applied to the plant over one period (``PLANT_STEP``), the blocks
#: below, and the accumulator lines ``ACCUMULATE_STATE(...)``, ``ACCUMULATE_INPUT(...)``.
SNIPPETS = {
    # agent i's input w[i] applied to the plant over one period (the exact zero-order hold,
    # :func:`~safecbf.model.constraints.held_motion`): xa[i], xb[i] updated, x1_old, x2_old, x2_new
    # and accel kept for the metrics
    "PLANT_STEP": """\
x1_old, x2_old = xa[i], xb[i]
accel = gain[i] * w[i] + drift_now[i]
x1_new, x2_new = C.held_motion(x1_old, x2_old, accel, dt, half_dt2)
xa[i], xb[i] = x1_new, x2_new
""",
}


#: ``AGENT_STATES(lo, hi)``: the metric accumulators of agents lo to hi - 1 at the step's
#: sample (:func:`~safecbf.run.metrics.accumulate_state`), in a loop of arithmetic alone. With
#: each accumulator a row of consecutive agents (:func:`~safecbf.run.metrics.new_accumulators`)
#: the compiler runs it, like :data:`AGENT_QPS`, on four agents at a time.
AGENT_STATES = """\
for i in range(np.uint64(LO), np.uint64(HI)):  # unsigned: no negative-index code
    ACCUMULATE_STATE(xa[i], xb[i], x01, p[i], v[i], gamma[i])
"""

#: ``APPLY_AGENTS(lo, hi)``: agents lo to hi - 1 record their step (loops that copy), apply
#: their inputs to the plant (:func:`~safecbf.model.constraints.held_motion`, the exact zero-order
#: hold) and fold them into the metrics (:func:`~safecbf.run.metrics.accumulate_input`). That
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
#: :func:`~safecbf.model.constraints.tanh`, the rows, and the closed form without its rounding
#: allowance (:func:`~safecbf.control.exact.closed_form`). An agent whose interval looks empty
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


SNIPPETS.update({
    "AGENT_QPS(": codegen.block(AGENT_QPS, "AGENT_QPS"),
    "AGENT_STATES(": codegen.block(AGENT_STATES, "AGENT_STATES"),
    "APPLY_AGENTS(": codegen.block(APPLY_AGENTS, "APPLY_AGENTS"),
    "ACCUMULATE_STATE(": lambda args: _accumulate("accumulate_state", STATE_ROWS, "st", args),
    "ACCUMULATE_INPUT(": lambda args: _accumulate("accumulate_input", INPUT_ROWS, "inp", args),
})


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


def module_text() -> str:
    """Return the run module's source, as it is generated and compiled.

    Returns
    -------
    str
    """
    snippets = {**compiled.SNIPPETS, **SNIPPETS}
    template = compiled.HEADER + RUN_TEMPLATE
    parallel = template.split("def _run(", 1)[1].split("\nrun_serial", 1)[0]
    parallel = "def _run_threads(" + codegen.expand(_version(parallel, "threads"), snippets)
    text = _version(template, "serial")
    return codegen.expand(text + "\n\n" + parallel + "\nrun_parallel = njit(cache=CACHE, "
                          "parallel=True, error_model=ERRORS)(_run_threads)\n", snippets)


#: What the hash of a run module follows, besides the controller's rows.
ROOTS = (*compiled.ROOTS, C.consensus_errors_csr, C.held_motion, metrics.accumulate_state,
         metrics.accumulate_input, metrics.note_first_infeasible, disturbances.drift_value,
         disturbances.band_excess, policies.fallback_input)

_LOADED: dict[tuple, pytypes.ModuleType] = {}


def run_kernels(controller: str) -> pytypes.ModuleType:
    """Return the generated module of ``controller``'s compiled run.

    Parameters
    ----------
    controller : str
        A key of :data:`~safecbf.control.rows.CONTROLLERS`.

    Returns
    -------
    module
        With ``run_serial`` and ``run_parallel`` (the time loop, one thread or threads over
        blocks of agents; compiled on first call, or loaded from the disk cache; no array
        passed to ``run_serial`` may share memory with another, see
        :class:`DistinctArrays`: :func:`safecbf.run.driver.simulate` is the caller that keeps
        this), ``rows_at`` (rows and intervals at given states, bit for bit the run's),
        ``mathematics_only`` (the run's mathematics without metrics, records or policy:
        the benchmark's floor, :func:`safecbf.bench.mathematics_floor`) and
        ``sample_metrics``, ``input_metrics`` (the accumulators of the step-by-step path).

    Raises
    ------
    ScenarioError
        If the controller's rows function cannot be compiled.
    """
    ctrl = CONTROLLERS[check_controller(controller)]
    cache_key = (ctrl.rows, len(ctrl.row_names))
    mod = _LOADED.get(cache_key)
    if mod is None:
        try:
            mod = codegen.generated_module("run", controller, module_text(),
                                           (ctrl.rows, *ROOTS), ctrl.rows, len(ctrl.row_names))
        except NumbaError as exc:
            raise codegen.cannot_compile(controller, ctrl.rows, exc) from exc
        _LOADED[cache_key] = mod
    return mod


def check_cache(controllers=None) -> int:
    """Discard the damaged disk-cache entries of the compiled step and run of ``controllers``.

    Compiles nothing: the entries of each module (its name computed as
    :func:`~safecbf.control.codegen.module_name` computes it) are checked as
    :func:`~safecbf.control.codegen.check_entries` does, each discarded one said in a line
    on stderr. The report build calls it before starting the notebooks' kernels, which must
    not write to stderr, so that they find a cache whose entries are whole or missing.

    Parameters
    ----------
    controllers : iterable of str, optional
        Default: every registered controller.

    Returns
    -------
    int
        How many entries were discarded.
    """
    step_text, run_text = compiled.module_text(), module_text()
    names = []
    for controller in CONTROLLERS if controllers is None else controllers:
        rows = CONTROLLERS[check_controller(controller)].rows
        names += [codegen.module_name("step", controller, step_text, (rows, *compiled.ROOTS)),
                  codegen.module_name("run", controller, run_text, (rows, *ROOTS))]
    return codegen.check_entries(names)



def kernel_constants(sc: Scenario) -> dict:
    """Return the compiled run's constant inputs (fresh, writable arrays)."""
    L = canonical_laplacian(sc)
    rho1, rho2, rho3, rho4 = sc.rho
    const = dict(p=sc.p, v=sc.v, w_max=sc.w_max, alpha=sc.alpha, f_hat=sc.f_hat,
                 gamma=sc.gamma, k1=sc.k1, k2=sc.k2, eps=sc.eps, lam=sc.lam, rho1=rho1,
                 rho2=rho2, rho3=rho3, rho4=rho4, slack_weight=sc.slack_weight, beta=sc.beta,
                 dt=sc.dt)
    per_agent = np.ascontiguousarray(np.broadcast_arrays(
        *(np.asarray(const[k], dtype=float) for k in compiled.PER_AGENT),
        np.empty(sc.n_agents))[:-1])
    return {
        # unsigned offsets and columns: the compiled loop then indexes with them directly,
        # without the code a signed index needs in case it counts from the end (the same
        # sums; fig3 4 % faster, median of alternated runs in one process)
        "csr": (np.array(L.indptr, dtype=np.uint64), np.array(L.indices, dtype=np.uint64),
                np.array(L.data, dtype=float)),
        "a0": np.array(sc.leader_weights, dtype=float), "per_agent": per_agent,
        "scalars": np.array([const[k] for k in compiled.SCALARS], dtype=float),
    }

