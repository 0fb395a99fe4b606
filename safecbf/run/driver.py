r"""The sampled-data closed loop, many steps: :func:`simulate`.

At every sampling instant :math:`t_k = k\,\Delta t` each agent solves its QP; the input is
held over :math:`[t_k, t_{k+1})` (zero-order hold) and the true plant
:math:`m_i \ddot x_{i1} = u_i` (or the model, :math:`\ddot x_{i1} = g_i u_i + \hat f_i`, when
``true_mass`` is ``None``) is integrated exactly: with a constant input the acceleration is
constant over the period. With the exact solver the whole time loop runs compiled
(:mod:`safecbf.run.compiled`), in chunks; otherwise step by step through
:class:`~safecbf.control.step.StepController`.
"""

from __future__ import annotations

import contextlib
import os
import time
import warnings

import numpy as np

from ..control.policies import POLICIES, infeasible_message
from ..control.rows import row_names
from ..control.step import StepController, check_arguments
from ..errors import InfeasibleStepError, SamplingBoundWarning, ScenarioError
from ..model import constraints as C
from ..model.band import DisturbanceError
from ..model.disturbances import plant
from ..model.scenario import (
    LEADER_CHECK_POINTS,
    MEMORY_SHARE,
    Scenario,
    available_memory,
    check_memory,
)
from .compiled import CSR, kernel_constants, run_kernels
from .metrics import new_accumulators
from .progress import Progress
from .result import RECORDS, SimulationResult, recording_bytes
from .result_file import versions

__all__ = ["check_initial_state", "check_sampling_period", "simulate"]

#: The threaded run's OpenMP threads sleep while they wait instead of spinning, unless the
#: environment says otherwise (read once, when the first threaded run loads OpenMP). Spinning
#: threads take the cores a busy machine's other processes need, and each other's: measured
#: on 2 cores at load 6.4, a ring of 10^4 agents on two threads took 1365 ns per agent-step
#: spinning against 177 sleeping (103 and 68 on one thread in the same two processes). At
#: load 1.1 they were as fast (23.6 and 25.4 ns against 36 on one thread), but spinning
#: threads also kept the other core busy through later one-thread runs (71 ns of CPU per
#: agent-step for 36 of wall time, against 35.5 for 35.5 sleeping).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

CHUNK_SECONDS = 0.25
#: Agent-steps of the first chunk (before the speed of this run is known).
FIRST_CHUNK_AGENT_STEPS = 200_000
#: Teams of at least this many agents use every core by default. Measured on 2 cores, rings
#: of QP2, medians of 7-15 interleaved runs each: two threads ran 0.88-1.26x as fast as one
#: at 100-500 agents (their start-up every step costs about what they save), 1.16-1.33x at
#: 1000 and 1.25-1.49x from 2000 to 10^5 agents. The result is the same bits either way.
THREAD_MIN_AGENTS = 2000
#: ... and at most one thread per this many agents (a machine of many cores gives each thread
#: a block of agents as large as that measurement's).
AGENTS_PER_THREAD = THREAD_MIN_AGENTS // 2
#: With the threads chosen automatically, a run that has threads starts on one thread and
#: times its chunks on both versions, running on the faster: after the first chunk, and then
#: every :data:`PROBE_EVERY` chunks, a short chunk (:data:`PROBE_SECONDS` at the other
#: version's last speed; a quarter of the first chunk before it has one) tries the other
#: version. A busy machine can make threads much slower than one: measured on 2 cores at
#: load 5.5, a ring of 10^4 agents took 819 ns per agent-step on two threads against 100 on
#: one. The result is the same bits on either.
PROBE_EVERY = 8
PROBE_SECONDS = 0.02


def _choose_threads(threads, n_agents: int) -> int:
    import numba

    available = numba.config.NUMBA_NUM_THREADS
    if threads is None:
        if n_agents < THREAD_MIN_AGENTS:
            return 1
        return max(1, min(available, n_agents // AGENTS_PER_THREAD))
    if (isinstance(threads, bool | np.bool_) or not isinstance(threads, int | np.integer)
            or threads < 1):
        raise ScenarioError(f"threads = {threads!r}, expected None (automatic) or a whole "
                            f"number >= 1", parameter="threads")
    return int(min(threads, available))


def _check_record(record, record_every) -> int:
    if not isinstance(record, str) or record not in RECORDS:
        raise ScenarioError(f"record = {record!r}, expected one of {list(RECORDS)}",
                            parameter="record")
    if (isinstance(record_every, bool | np.bool_)
            or not isinstance(record_every, int | np.integer) or record_every < 1):
        raise ScenarioError(f"record_every = {record_every!r}, expected a whole number >= 1",
                            parameter="record_every")
    return int(record_every)


def simulate(
    scenario: Scenario, controller: str, solver: str = "exact", on_infeasible: str = "midpoint",
    steps: int | None = None, progress: bool | None = None,
    clarabel_tolerances: dict | None = None, record: str = "states", record_every: int = 1,
    threads: int | None = None, compiled: bool | None = None,
    beyond_sampling_bound: bool = False,
) -> SimulationResult:
    """Simulate the sampled-data closed loop on ``[0, T]``.

    With ``solver="exact"`` the whole time loop runs compiled (:mod:`safecbf.run.compiled`),
    called once per chunk of steps (about :data:`CHUNK_SECONDS` each) so that progress is
    reported and Ctrl-C stops the run between chunks; otherwise one
    :meth:`~safecbf.control.step.StepController.solve` per step.

    Parameters
    ----------
    scenario : Scenario
        What to simulate.
    controller : {"clf", "qp1", "qp2", "qp2_sd"}
        Which QP each agent solves (or a controller registered in ``qp.CONTROLLERS``).
    solver : {"exact", "clarabel"}
        Closed-form solver (fast) or cvxpy + Clarabel (reference).
    on_infeasible : {"midpoint", "brake", "raise"}
        Policy where a QP has no solution (:class:`~safecbf.control.step.StepController`).
    steps : int, optional
        Simulate only the first ``steps`` sampling periods (default: all of ``[0, T]``).
    progress : bool, optional
        Print progress on stderr (first after a second, then every two seconds); default:
        on in a terminal, off under CI and pytest.
    clarabel_tolerances : dict, optional
        Clarabel settings for ``solver="clarabel"``.
    record : {"states", "full", "summary"}
        What to keep (see :class:`SimulationResult`): the states and inputs, from which
        everything else is recomputed on demand (default); every array; or only the
        metrics' accumulators.
    record_every : int
        Keep every k-th sample and step (the metrics still see every step).
    threads : int, optional
        Threads over the agents for the compiled run; default: every core for teams of at
        least :data:`THREAD_MIN_AGENTS` agents (at most one per :data:`AGENTS_PER_THREAD`),
        one thread below, and a run with threads falls back to one thread while two do not
        pay (:data:`PROBE_EVERY`; ``metadata["threaded_steps"]`` counts the steps run on
        threads). A number given is used as given. The result is the same bits whatever
        the number.
    compiled : bool, optional
        ``None`` (default): the compiled run for ``solver="exact"``; ``False``: one
        compiled step per Python loop iteration (the step-by-step path, which the tests
        compare with the compiled run); ``True``: require the compiled run.
    beyond_sampling_bound : bool
        ``qp2_sd`` only: run even where ``dt`` is above the sampling period its guarantee
        holds for (:func:`~safecbf.model.constraints.sampling_bound`, mathematics §9), with a
        :class:`~safecbf.errors.SamplingBoundWarning` issued once and kept in
        ``metadata["warnings"]``. Default: such a run is refused.

    Returns
    -------
    SimulationResult

    Raises
    ------
    ScenarioError
        If an argument is invalid, ``qp2_sd``'s ``dt`` is above its guaranteed bound for
        some agent (unless ``beyond_sampling_bound``), or the run would record more than
        fits in memory (the message gives the estimate, the memory available, the cheaper
        record mode and the number of steps that fit).
    InfeasibleStepError, SolverFailureError
        With ``on_infeasible="raise"``.
    BaseException
        Whatever stops the run midway (these errors, a user controller's own error,
        ``KeyboardInterrupt``, ``MemoryError``) is re-raised with the run so far attached as
        ``exc.partial_result``: a :class:`SimulationResult` of exactly the steps completed,
        whose ``metadata["stopped_by"]`` names the exception.
    """
    if progress is not None and not isinstance(progress, bool | np.bool_):
        raise ScenarioError(f"progress = {progress!r}, expected True, False or None",
                            parameter="progress")
    every = _check_record(record, record_every)
    if compiled not in (None, True, False):
        raise ScenarioError(f"compiled = {compiled!r}, expected None, True or False",
                            parameter="compiled")
    check_arguments(scenario, controller, solver, on_infeasible)
    the_plant = plant(scenario)
    use_compiled = solver == "exact" and compiled is not False and the_plant.compiled
    if compiled and solver != "exact":
        raise ScenarioError(f"compiled = True needs solver='exact', not {solver!r}",
                            parameter="compiled")
    if compiled and not the_plant.compiled:
        raise ScenarioError(
            f"compiled = True: the disturbance {scenario.disturbance!r} is not one of "
            "safecbf.disturbances' ready-made ones, so it runs step by step only; use "
            "compiled=None", parameter="compiled")
    n_threads = _choose_threads(threads, scenario.n_agents)
    sc = scenario
    n_total = sc.n_steps
    if steps is not None:
        if not (isinstance(steps, int | np.integer) and not isinstance(steps, bool | np.bool_)
                and 0 <= steps <= n_total):
            raise ScenarioError(f"steps = {steps!r}, expected an integer in [0, {n_total}] "
                                f"(T / dt = {n_total} sampling periods)", parameter="steps")
        n_total = int(steps)
    check_initial_state(scenario, controller)
    sampling_warning = check_sampling_period(scenario, controller, beyond_sampling_bound)
    n = sc.n_agents
    n_rows = len(row_names(controller))
    _check_recording_memory(sc, n_total, n_rows, record, every, solver)

    setup_start = time.perf_counter()
    ctrl = StepController(sc, controller, solver, on_infeasible, clarabel_tolerances,
                          compile_step=not use_compiled)
    if use_compiled:

        mod = run_kernels(controller)
    else:
        mod = kernels_for_metrics(controller)
    setup_time = time.perf_counter() - setup_start  # compilation, not counted in step_time

    t_grid, lead_pos, lead_vel, used_vel = leader_samples(sc, n_total)

    keep = record != "summary"
    full = record == "full"
    m_samples = n_total // every + 1 if keep else 0
    m_steps = (n_total + every - 1) // every if keep else 0
    x1 = np.empty((m_samples, n))
    x2 = np.empty((m_samples, n))
    if keep:
        x1[0], x2[0] = sc.x1_0, sc.x2_0
    w = np.empty((m_steps, n))
    delta = np.empty((m_steps, n))
    status = np.zeros((m_steps, n), dtype=np.int8)
    step_time = np.zeros(m_steps)
    rows_shape = (m_steps, n_rows, n) if full else (0, n_rows, n)
    rows_a, rows_b = np.zeros(rows_shape), np.zeros(rows_shape)
    lower = np.empty((m_steps if full else 0, n))
    upper = np.empty((m_steps if full else 0, n))
    qp_time = np.zeros((m_steps, n)) if (solver == "clarabel" and keep) else None
    metrics = new_accumulators(n, n_total + 1)

    # Plant: acceleration = gain * w + drift, constant over each period.
    gain = the_plant.gain
    dt = sc.dt
    half_dt2 = 0.5 * dt * dt
    bar = Progress(n_total, f"{sc.name} {controller}", progress)
    info = {"engine": "compiled" if use_compiled else "step", "threads": n_threads,
            "chunks": 0}
    if sampling_warning is not None:
        info["warnings"] = [sampling_warning]
    sampled = [-1]  # the last sample folded into the accumulators

    def result(k_done: int, wall: float, stopped_by: BaseException | None = None):
        m = k_done
        if sampled[0] < m:  # the state the run stopped at: count it as a sample
            mod.sample_metrics(m, xa, xb, lead_pos[m], bounds[0], bounds[1], bounds[2],
                               metrics["acc"], metrics["series"])
            sampled[0] = m
        compile_s = info.get("_compile_s", 0.0)
        public = {k: v for k, v in info.items() if not k.startswith("_")}
        metadata = {"scenario": sc.to_dict(), "provenance": dict(sc.provenance),
                    "versions": versions(), "wall_time_s": wall - compile_s,
                    "setup_time_s": setup_time + compile_s,
                    "steps_completed": m, "steps_requested": n_total,
                    "complete": stopped_by is None, "record": record, "record_every": every,
                    **public}
        if stopped_by is not None:
            text = str(stopped_by)
            metadata["stopped_by"] = (type(stopped_by).__name__ + (f": {text}" if text else "")
                                      )[:500]
        ms, mw = (m // every + 1, (m + every - 1) // every) if keep else (0, 0)
        acc = {"acc": metrics["acc"].copy(), "series": metrics["series"][:, : m + 1].copy(),
               "first": metrics["first"].copy()}
        arrays = {}
        if keep:
            arrays = dict(t=t_grid[: m + 1: every].copy(), x1=x1[:ms], x2=x2[:ms],
                          leader=np.array(lead_pos[: m + 1: every]),
                          leader_velocity=np.array(lead_vel[: m + 1: every]),
                          w=w[:mw], delta=delta[:mw], status=status[:mw],
                          step_time=step_time[:mw])
            if full:
                arrays.update(rows_a=rows_a[:mw], rows_b=rows_b[:mw], lower=lower[:mw],
                              upper=upper[:mw], u=w[:mw] / sc.g)
            if qp_time is not None:
                arrays["qp_time"] = qp_time[:mw]
        return SimulationResult(
            **arrays, p=np.array(sc.p), v=np.array(sc.v), q=np.array(sc.q),
            gamma=np.array(sc.gamma), controller=controller, solver=solver,
            on_infeasible=on_infeasible, row_names=row_names(controller), metadata=metadata,
            record=record, record_every=every, accumulators=acc,
        )

    bounds = (np.array(sc.p, dtype=float), np.array(sc.v, dtype=float),
              np.array(sc.gamma, dtype=float))
    xa, xb = np.array(sc.x1_0, dtype=float), np.array(sc.x2_0, dtype=float)
    start = time.perf_counter()
    perf = time.perf_counter
    done = 0
    try:
        if use_compiled:
            done = _run_compiled(mod, sc, n_total, every, POLICIES.index(on_infeasible),
                                 n_threads, threads is None, xa, xb, lead_pos, used_vel,
                                 the_plant, dt,
                                 half_dt2, x1, x2, w, delta, status, full, lower, upper, rows_a,
                                 rows_b, step_time, metrics, sampled, bar, info, controller,
                                 t_grid)
        else:
            solve = ctrl.solve
            acc, series, first = metrics["acc"], metrics["series"], metrics["first"]
            g, q = np.array(sc.g, dtype=float), np.array(sc.q, dtype=float)
            for k in range(n_total):
                mod.sample_metrics(k, xa, xb, lead_pos[k], bounds[0], bounds[1], bounds[2],
                                   acc, series)
                sampled[0] = k
                t0 = perf()
                sol = solve(t_grid[k], xa, xb, lead_pos[k], used_vel[k])
                elapsed = perf() - t0
                wk = sol.w
                accel = gain * wk + the_plant.drift(t_grid[k], xa, xb)
                x1_new, x2_new = C.held_motion(xa, xb, accel, dt, half_dt2)
                mod.input_metrics(k, wk, sol.status, g, q, xa, xb, x2_new, accel, bounds[0],
                                  acc, first)
                if keep and k % every == 0:
                    j = k // every
                    step_time[j] = elapsed
                    w[j], delta[j], status[j] = wk, sol.delta, sol.status
                    if full:
                        lower[j], upper[j] = sol.lower, sol.upper
                        rows_a[j], rows_b[j] = sol.qp.a, sol.qp.b
                    if qp_time is not None:
                        qp_time[j] = sol.qp_time
                if keep and (k + 1) % every == 0:
                    x1[(k + 1) // every], x2[(k + 1) // every] = x1_new, x2_new
                xa, xb = x1_new, x2_new
                done = k + 1
                bar.update(done)
    except BaseException as exc:  # anything, Ctrl-C included: keep the run so far
        bar.close(completed=False)
        if use_compiled and "_progress" in info:
            done = int(info["_progress"][0])
        try:
            partial = result(done, perf() - start, stopped_by=exc)
        except Exception:  # e.g. no memory left even for the summary copies
            partial = None
        with contextlib.suppress(AttributeError, TypeError):
            exc.partial_result = partial
        raise
    bar.close()
    return result(n_total, perf() - start)


def kernels_for_metrics(controller: str):
    """Return the generated module whose accumulators the step-by-step path calls.

    Its metric functions do not involve the controller's rows, so a controller Numba
    cannot compile (run with Clarabel) still gets them: the module is then the one of the
    paper's controller ``"clf"``.

    Parameters
    ----------
    controller : str
        Controller name.

    Returns
    -------
    module
    """
    try:
        return run_kernels(controller)
    except ScenarioError:
        return run_kernels("clf")


def leader_samples(sc: Scenario, n_total: int) -> tuple[np.ndarray, ...]:
    """Return the first ``n_total + 1`` instants, the leader's state and the velocity used.

    The velocity the followers use is the leader's where the scenario says they know it,
    else zero. The leader's speed is checked at every instant where the scenario checked
    only a sample of them.

    Parameters
    ----------
    sc : Scenario
    n_total : int
        Steps.

    Returns
    -------
    t_grid, lead_pos, lead_vel, used_vel : ndarray, shape (n_total + 1,)
        ``lead_pos`` and ``used_vel`` C-contiguous, as the compiled run takes them.
    """
    t_grid = np.arange(n_total + 1) * sc.dt  # the first n_total + 1 instants of time_grid
    lead_pos, lead_vel = sc.leader_state(t_grid)
    if sc.n_steps + 1 > LEADER_CHECK_POINTS:  # the scenario checked only a sample
        sc._check_leader_speed(t_grid, lead_vel)
    used_vel = lead_vel if sc.leader_velocity_known else np.zeros_like(t_grid)
    return t_grid, np.ascontiguousarray(lead_pos), lead_vel, np.ascontiguousarray(used_vel)


class Chunks:
    """Which version of the time loop runs the next chunk of steps, and how many.

    Chunks last about :data:`CHUNK_SECONDS` each at the speed the version last ran at (the
    first is ``first`` steps; each at most 8 times the one before). With ``adapt`` and
    threads, the run starts on one thread and, after the first chunk and then every
    :data:`PROBE_EVERY` chunks, runs a short chunk on the other version (:data:`PROBE_SECONDS`
    at its last speed, at most its usual chunk; a quarter of ``first`` before it has one);
    every other chunk runs on the version whose last chunk was the faster.

    >>> c = Chunks(2, adapt=True, first=100)
    >>> c.next()
    (1, 100)
    >>> c.done(1, 100, elapsed=0.01)  # 10^4 steps per second on one thread
    >>> c.next()  # a short try on two threads
    (2, 25)
    >>> c.done(2, 25, elapsed=0.01)   # 2500 per second: slower
    >>> c.next()  # one thread again, a chunk 8 times the first (0.25 s would be 2500 steps)
    (1, 800)
    """

    def __init__(self, n_threads: int, adapt: bool, first: int):
        self.n_threads, self.first = n_threads, first
        self.adapt = adapt and n_threads > 1
        self.chunk = {1: first, n_threads: first}  # steps of the next chunk on each version
        self.rate: dict[int, float] = {}  # steps per second of each version's last chunk
        self.current = 1 if self.adapt else n_threads
        self.since_probe = 0

    def next(self) -> tuple[int, int]:
        """Return the threads and the number of steps of the next chunk."""
        if not (self.adapt and self.rate):
            return self.current, self.chunk[self.current]
        best = max(self.rate, key=self.rate.get)
        other = 1 if best == self.n_threads else self.n_threads
        if other not in self.rate or self.since_probe >= PROBE_EVERY:  # try the other one
            self.current, self.since_probe = other, 0
            if other in self.rate:
                return other, max(1, min(self.chunk[other],
                                         int(PROBE_SECONDS * self.rate[other])))
            return other, max(1, self.first // 4)
        self.current, self.since_probe = best, self.since_probe + 1
        return best, self.chunk[best]

    def done(self, threads: int, steps: int, elapsed: float) -> None:
        """Record that ``steps`` steps on ``threads`` took ``elapsed`` seconds."""
        self.rate[threads] = steps / max(elapsed, 1e-6)
        self.chunk[threads] = int(min(max(self.first, self.rate[threads] * CHUNK_SECONDS),
                                      8 * max(self.chunk[threads], steps)))


def _run_compiled(mod, sc, n_total, every, policy, n_threads, adapt, xa, xb, lead_pos,
                  used_vel, the_plant, dt, half_dt2, x1, x2, w, delta, status, full, lower, upper,
                  rows_a, rows_b, step_time, metrics, sampled, bar, info, controller,
                  t_grid) -> int:
    """Run the compiled loop chunk by chunk; return the number of steps completed."""
    import numba


    n = sc.n_agents
    const = kernel_constants(sc)
    csr = CSR(*const["csr"])
    g, q = np.array(sc.g, dtype=float), np.array(sc.q, dtype=float)
    scratch = [np.empty(n), np.empty(n), np.zeros(n, dtype=np.int8), np.empty(n),
               np.empty(n)]
    progress = np.zeros(2, dtype=np.int64)
    progress[1] = -1
    pl = the_plant
    drift_now = np.array(pl.params[0], dtype=float)  # the constant drift, or overwritten
    band = np.full(1, -1, dtype=np.int64)  # the agent whose disturbance left its band
    info["_progress"] = progress
    kernels = {1: mod.run_serial}
    if n_threads > 1:
        kernels[n_threads] = mod.run_parallel
        info["threaded_steps"] = 0
    previous = numba.get_num_threads()

    def call(k0, k1, th):
        return kernels[th](k0, k1, every, policy, th, xa, xb, lead_pos, used_vel, csr,
                           const["a0"], const["per_agent"], const["scalars"], pl.gain, pl.kind,
                           pl.params, pl.table, pl.hold, drift_now, band, g, q,
                           dt, half_dt2, x1, x2, w, delta, status, full, lower, upper, rows_a,
                           rows_b, *scratch, metrics["acc"], metrics["first"],
                           metrics["series"], progress)

    if n_threads > 1:
        numba.set_num_threads(n_threads)
    adapt = adapt and n_threads > 1
    try:
        t0 = time.perf_counter()
        call(0, 0, n_threads)  # compile (or load from the disk cache) before anything is timed
        if adapt:
            call(0, 0, 1)
        info["_compile_s"] = time.perf_counter() - t0
        k = 0
        chunks = Chunks(n_threads, adapt, max(1, FIRST_CHUNK_AGENT_STEPS // n))
        while k < n_total:
            th, steps = chunks.next()
            k1 = min(n_total, k + steps)
            t0 = time.perf_counter()
            stopped = call(k, k1, th)
            elapsed = time.perf_counter() - t0
            sampled[0] = int(progress[1])
            info["chunks"] += 1
            reached = int(progress[0])
            if th > 1:
                info["threaded_steps"] += reached - k
            if reached > k:  # spread the chunk's time over its recorded steps
                j0, j1 = (k + every - 1) // every, (reached + every - 1) // every
                step_time[j0:j1] = elapsed / (reached - k)
            if band[0] >= 0:  # a disturbance left its band at step `stopped`
                t = float(t_grid[stopped])
                pl.drift(t, xa, xb)  # raises DisturbanceError, with the value
                raise DisturbanceError(f"agent {band[0] + 1} (index {band[0]}) at t = {t:g} s: "
                                       "the disturbance left its band", agent=int(band[0]),
                                       time=t)
            if stopped < k1:  # the raise policy stopped the run at step `stopped`
                bad = np.flatnonzero(scratch[2] != 0).tolist()
                t = float(t_grid[stopped])
                raise InfeasibleStepError(
                    infeasible_message(controller, t, bad, scratch[3], scratch[4]),
                    agents=bad, time=t)
            chunks.done(th, k1 - k, elapsed)
            k = k1
            bar.update(k)
    finally:
        if n_threads > 1:
            numba.set_num_threads(previous)
    return n_total


def _check_recording_memory(sc, n_total, n_rows, record, every, solver) -> None:
    n = sc.n_agents
    need = recording_bytes(n, n_total, n_rows, record, every, solver)
    cheaper = ""
    if record != "summary":
        small = recording_bytes(n, n_total, n_rows, "summary", 1, solver)
        if small < MEMORY_SHARE * (available_memory() or float("inf")):
            cheaper = (f"record='summary' (metrics only) needs about {small / 1e9:.3g} GB, "
                       f"or keep fewer samples with record_every; or ")
    per_step = max(1, need // max(1, n_total + 1))
    check_memory(
        need,
        f"simulating {sc.name} (record={record!r}) with T = {sc.T:g} s at dt = {sc.dt:g} s, "
        f"{n_total:,} steps for N = {n} agents,",
        cheaper + "simulate fewer steps (steps= in Python, --steps on the command line; at "
        "most about {fit} fit), a shorter T or a larger dt",
        "T", unit_bytes=per_step,
    )


def check_initial_state(scenario: Scenario, controller: str) -> None:
    r"""Check the initial state a controller's guarantee starts from (QP1's, ``qp2_sd``'s).

    Every controller needs the initial state inside the safe set (the scenario checks that);
    QP1 also needs :math:`\dot h_r(0) + \rho_2 h_r(0) > 0`, and ``qp2_sd`` a state of the
    sampled safe set of mathematics §9.

    Parameters
    ----------
    scenario : Scenario
    controller : str

    Raises
    ------
    ScenarioError
        Naming the agent and the condition.
    """
    if controller == "qp1":
        _check_qp1_initial(scenario)
    elif controller == "qp2_sd":
        _check_sampled_initial(scenario)


def check_sampling_period(scenario: Scenario, controller: str,
                          beyond_sampling_bound: bool = False) -> str | None:
    r"""Refuse a ``qp2_sd`` run whose ``dt`` is above its guaranteed bound (mathematics §9).

    Parameters
    ----------
    scenario : Scenario
    controller : str
    beyond_sampling_bound : bool
        Run anyway: warn once (:class:`~safecbf.errors.SamplingBoundWarning`) instead.

    Returns
    -------
    str or None
        The warning's sentence where the run goes beyond the bound, else None.

    Raises
    ------
    ScenarioError
        One line naming ``dt``, the first agent above its bound, the value and the bound.
    """
    if not isinstance(beyond_sampling_bound, bool | np.bool_):
        raise ScenarioError(f"beyond_sampling_bound = {beyond_sampling_bound!r}, expected "
                            "True or False", parameter="beyond_sampling_bound")
    if controller != "qp2_sd":
        return None
    return refuse_beyond_sampling_bound(scenario.dt, C.sampling_bound(scenario),
                                        beyond_sampling_bound,
                                        "safecbf.model.constraints.sampling_bound")


def refuse_beyond_sampling_bound(dt: float, bound, beyond: bool, source: str) -> str | None:
    """Refuse ``dt`` above any agent's ``bound`` in one line, or (``beyond``) warn once.

    Parameters
    ----------
    dt : float
    bound : ndarray, shape (N,)
        Each agent's guaranteed sampling period.
    beyond : bool
        Warn (:class:`~safecbf.errors.SamplingBoundWarning`) instead of refusing.
    source : str
        Where the bound comes from, for the message.

    Returns
    -------
    str or None
        The warning's sentence where the run goes beyond the bound, else None.
    """
    over = np.flatnonzero(dt > bound)
    if not over.size:
        return None
    i = int(over[0])
    more = f" (and {over.size - 1} more agents)" if over.size > 1 else ""
    text = (f"dt = {dt:g} s is above qp2_sd's guaranteed sampling period for agent "
            f"{i + 1} (index {i}){more}: Delta t_max = {bound[i]:.6g} s (mathematics §9, "
            f"{source})")
    if not beyond:
        raise ScenarioError(text + "; expected dt <= Delta t_max, or "
                            "beyond_sampling_bound=True to run without the guarantee",
                            parameter="dt", agent=i)
    text += "; running without the guarantee (beyond_sampling_bound=True)"
    warnings.warn(text, SamplingBoundWarning, stacklevel=4)
    return text


def _check_sampled_initial(sc: Scenario) -> None:
    r"""``qp2_sd`` is guaranteed from the sampled safe set :math:`S_{\Delta t}` (mathematics §9)."""
    s = StepController(sc, "qp2", compile_step=False).local_info(
        np.array(sc.x1_0, dtype=float), np.array(sc.x2_0, dtype=float), 0.0, 0.0)
    bad = np.flatnonzero(~C.in_sampled_safe_set(s))
    if bad.size:
        i = int(bad[0])
        raise ScenarioError(
            f"agent {i + 1} (index {i}): the initial state (x1, x2) = ({sc.x1_0[i]:g}, "
            f"{sc.x2_0[i]:g}) is outside the sampled safe set of qp2_sd at dt = {sc.dt:g} "
            "(|x2| <= v and both braking barriers >= 0 with p - a_max dt^2/8 and 0.999 gamma); "
            "expected a state the guarantee starts from", parameter="x1_0", agent=i)


def _check_qp1_initial(sc: Scenario) -> None:
    r"""QP1 needs :math:`\dot h_r(0) + \rho_2 h_r(0) > 0` (the exponential CBF's precondition)."""
    hdot = -2 * sc.x1_0 * sc.x2_0
    cond = hdot + sc.rho[1] * C.position_barrier(sc.x1_0, sc.p)
    bad = np.flatnonzero(cond <= 0)
    if bad.size:
        i = int(bad[0])
        raise ScenarioError(
            f"agent {i + 1} (index {i}): hdot_r(0) + rho2*h_r(0) = {cond[i]:g}, expected > 0 "
            "for the exponential CBF of QP1", parameter="x1_0", agent=i,
        )


