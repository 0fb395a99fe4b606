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
import time

import numpy as np

from .scenarios import paper, ring
from .simulate import simulate, versions

SIZES = (5, 100, 1000, 10_000)
EXACT_STEPS = {5: 5000, 100: 2000, 1000: 1000, 10_000: 200}
CLARABEL_STEPS = {5: 100, 100: 10, 1000: 2, 10_000: 1}


def _per_step(controller: str, n: int, solver: str, steps: int) -> tuple[float, float]:
    sc = ring(n, base="fig3", T=max(steps, 1) * 1e-3)
    res = simulate(sc, controller, solver=solver, steps=steps, progress=False)
    step = float(np.median(res.step_time))
    return step, step / n


def run(sizes=SIZES, controller: str = "qp2", clarabel_budget_s: float = 30.0) -> list[dict]:
    """Measure both solvers at each size.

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
    """
    rows = []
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
        rows.append(row)
    return rows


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


def main(argv=None) -> int:
    """Print the benchmark table.

    Parameters
    ----------
    argv : list of str, optional
        Command-line arguments.

    Returns
    -------
    int
        Exit status.
    """
    parser = argparse.ArgumentParser(prog="python -m safecbf.bench", description=__doc__)
    parser.add_argument("--sizes", type=int, nargs="+", default=list(SIZES))
    parser.add_argument("--controller", default="qp2", choices=("clf", "qp1", "qp2"))
    args = parser.parse_args(argv)
    v = versions()
    print(f"safecbf benchmark  python {v['python']}  numpy {v['numpy']}  numba {v['numba']}  "
          f"cvxpy {v['cvxpy']}  clarabel {v['clarabel']}  {platform.machine()}  "
          f"{os.cpu_count()} cores")
    pr = paper_run()
    print(f"\npaper scenario fig3 (QP2, N = 5, {pr['steps']} steps), exact solver: "
          f"{pr['wall_s']:.2f} s  ({pr['per_step_us']:.1f} us per simulated step, recording "
          f"included); first run with compilation {pr['first_s']:.2f} s\n")
    print(f"controller {args.controller}; median over the steps of each run")
    head = (f"{'N':>6} | {'exact / step':>14} | {'exact / QP':>13} | {'clarabel / step':>16} | "
            f"{'clarabel / QP':>14} | {'ratio':>8}")
    print(head)
    print("-" * len(head))
    for r in run(args.sizes, args.controller):
        ratio = "" if r["ratio"] is None else f"{r['ratio']:7.0f}x"
        print(f"{r['n']:>6} | {_fmt(r['exact_step_s'], 1e6, 'us'):>14} | "
              f"{_fmt(r['exact_qp_s'], 1e6, 'us'):>13} | "
              f"{_fmt(r['clarabel_step_s'], 1e3, 'ms'):>16} | "
              f"{_fmt(r['clarabel_qp_s'], 1e6, 'us'):>14} | {ratio:>8}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
