"""Benchmark: ``python -m safecbf.bench`` (``make bench``).

Times the two solvers side by side in one run, on the paper's QP2 scenario scaled to
N = 5, 100, 1000 and 10 000 agents (a ring; see :func:`safecbf.scenarios.ring`), and the
full 5-agent, 50 000-step paper scenario with the exact solver. The per-step columns time one
control step (every agent's QP); the paper run times whole simulations. Prints a table; nothing is
asserted here (speed goals are read off this output, not enforced by flaky tests).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from collections.abc import Iterator

import numpy as np

from .errors import SafeCBFError
from .qp import row_names
from .scenario import check_memory
from .scenarios import BYTES_PER_AGENT, paper, ring
from .simulate import recording_bytes, simulate, versions

SIZES = (5, 100, 1000, 10_000)
EXACT_STEPS = {5: 5000, 100: 2000, 1000: 1000, 10_000: 200}
CLARABEL_STEPS = {5: 100, 100: 10, 1000: 2, 10_000: 1}


def _per_step(controller: str, n: int, solver: str, steps: int) -> tuple[float, float]:
    sc = ring(n, base="fig3", T=max(steps, 1) * 1e-3)
    res = simulate(sc, controller, solver=solver, steps=steps, progress=False)
    step = float(np.median(res.step_time))
    return step, step / n


def check_sizes(sizes, controller: str = "qp2") -> list[int]:
    """Check every size before anything is measured.

    Parameters
    ----------
    sizes : sequence of int
        Numbers of agents.
    controller : str
        Controller to time (its number of rows enters the memory estimate).

    Returns
    -------
    list of int

    Raises
    ------
    ScenarioError
        If a size is not a whole number >= 1, or its runs would not fit in memory.
    """
    from .scenarios import _agent_count

    out = []
    n_rows = len(row_names(controller))
    for n in sizes:
        n = _agent_count(n)
        steps = EXACT_STEPS.get(n, 100)
        check_memory(BYTES_PER_AGENT * n + recording_bytes(n, steps, n_rows),
                     f"the benchmark at N = {n} agents ({steps} steps)",
                     "expected a smaller --sizes", "n")
        out.append(n)
    return out


def iter_rows(sizes=SIZES, controller: str = "qp2",
              clarabel_budget_s: float = 30.0) -> Iterator[dict]:
    """Measure both solvers at each size, yielding each row as soon as it is measured.

    Parameters
    ----------
    sizes : sequence of int
        Numbers of agents (checked first, see :func:`check_sizes`).
    controller : str
        Controller to time.
    clarabel_budget_s : float
        Skip the Clarabel measurement when its predicted time exceeds this.

    Yields
    ------
    dict
        ``n``, per-step and per-QP times of each solver, their ratio.

    Raises
    ------
    ScenarioError
        If a size is invalid (before anything is measured).
    """
    sizes = check_sizes(sizes, controller)
    clarabel_per_qp = None
    for n in sizes:
        ex_step, ex_qp = _per_step(controller, n, "exact", EXACT_STEPS.get(n, 100))
        row = {"n": n, "exact_step_s": ex_step, "exact_qp_s": ex_qp,
               "clarabel_step_s": None, "clarabel_qp_s": None, "ratio": None}
        steps = CLARABEL_STEPS.get(n, 1)
        predicted = None if clarabel_per_qp is None else clarabel_per_qp * n * steps
        if predicted is None or predicted <= clarabel_budget_s:
            cl_step, clarabel_per_qp = _per_step(controller, n, "clarabel", steps)
            row.update(clarabel_step_s=cl_step, clarabel_qp_s=clarabel_per_qp,
                       ratio=cl_step / ex_step)
        yield row


def run(sizes=SIZES, controller: str = "qp2", clarabel_budget_s: float = 30.0) -> list[dict]:
    """Measure both solvers at each size (all rows of :func:`iter_rows`).

    Parameters
    ----------
    sizes : sequence of int
        Numbers of agents.
    controller : str
        Controller to time.
    clarabel_budget_s : float
        Skip the Clarabel measurement when its predicted time exceeds this.

    Returns
    -------
    list of dict
        One row per size: ``n``, per-step and per-QP times of each solver, their ratio.

    Raises
    ------
    ScenarioError
        If a size is invalid (before anything is measured).
    """
    return list(iter_rows(sizes, controller, clarabel_budget_s))


def paper_run() -> dict:
    """Wall time of the full 5-agent, 50 000-step fig3 scenario with the exact solver.

    Run twice: the first run in this process includes compiling the step kernel (about a
    second), the second is the steady state.

    Returns
    -------
    dict
        ``steps``, ``first_s`` (with compilation), ``wall_s`` (second run), ``per_step_us``.
    """
    sc = paper("fig3")
    walls = []
    for _ in range(2):
        start = time.perf_counter()
        res = simulate(sc, "qp2", progress=False)
        walls.append(time.perf_counter() - start)
    steps = res.w.shape[0]
    return {"steps": steps, "first_s": walls[0], "wall_s": walls[1],
            "per_step_us": walls[1] / steps * 1e6}


def _fmt(x, scale, unit):
    return "skipped" if x is None else f"{x * scale:10.2f} {unit}"


def _size(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number of agents") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"{n} agents: a size must be at least 1")
    return n


def main(argv=None) -> int:
    """Print the benchmark table, each line as soon as it is measured.

    Parameters
    ----------
    argv : list of str, optional
        Command-line arguments.

    Returns
    -------
    int
        Exit status: 0, 2 for an invalid size (refused before anything runs), 130 on Ctrl-C.
    """
    from .__main__ import OneLineParser

    parser = OneLineParser(prog="python -m safecbf.bench",
                           description="Time the exact solver against the cvxpy + Clarabel "
                                       "reference on rings of N agents, and the full fig3 run.")
    parser.add_argument("--sizes", type=_size, nargs="+", default=list(SIZES),
                        metavar="N", help=f"numbers of agents (default: {list(SIZES)})")
    parser.add_argument("--controller", default="qp2", choices=("clf", "qp1", "qp2"))
    parser.add_argument("--paper-run", action=argparse.BooleanOptionalAction, default=True,
                        help="time the full 5-agent, 50 000-step fig3 run first (default: on)")
    args = parser.parse_args(argv)
    try:
        check_sizes(args.sizes, args.controller)
        _print_table(args)
    except SafeCBFError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return 0


def _print_table(args) -> None:
    def out(line: str = "") -> None:
        print(line, flush=True)

    v = versions()
    out(f"safecbf benchmark  python {v['python']}  numpy {v['numpy']}  numba {v['numba']}  "
        f"cvxpy {v['cvxpy']}  clarabel {v['clarabel']}  {platform.machine()}  "
        f"{os.cpu_count()} cores")
    if args.paper_run:
        pr = paper_run()
        out(f"\npaper scenario fig3 (QP2, N = 5, {pr['steps']} steps), exact solver: "
            f"{pr['wall_s']:.2f} s  ({pr['per_step_us']:.1f} us per simulated step, recording "
            f"included); first run with compilation {pr['first_s']:.2f} s\n")
    out(f"controller {args.controller}; median over the steps of each run")
    head = (f"{'N':>6} | {'exact / step':>14} | {'exact / QP':>13} | {'clarabel / step':>16} | "
            f"{'clarabel / QP':>14} | {'ratio':>8}")
    out(head)
    out("-" * len(head))
    for r in iter_rows(args.sizes, args.controller):
        ratio = "" if r["ratio"] is None else f"{r['ratio']:7.0f}x"
        out(f"{r['n']:>6} | {_fmt(r['exact_step_s'], 1e6, 'us'):>14} | "
            f"{_fmt(r['exact_qp_s'], 1e6, 'us'):>13} | "
            f"{_fmt(r['clarabel_step_s'], 1e3, 'ms'):>16} | "
            f"{_fmt(r['clarabel_qp_s'], 1e6, 'us'):>14} | {ratio:>8}")


if __name__ == "__main__":
    raise SystemExit(main())
