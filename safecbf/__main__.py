"""Command line: ``python -m safecbf simulate fig3 --controller qp2`` and ``... report``."""

from __future__ import annotations

import argparse
import sys

from .errors import SafeCBFError


def _fmt_summary(s: dict) -> str:
    inf = s["infeasible"]
    first = "never" if inf["first_time"] is None else (
        f"first at t = {inf['first_time']:.3f} s, agent(s) "
        f"{[i + 1 for i in inf['first_agents']]}")
    lines = [
        f"scenario {s['scenario']}  controller {s['controller']}  solver {s['solver']}  "
        f"{s['steps']} steps to T = {s['T']:g} s  ({s['wall_time_s']:.2f} s wall)",
        "max constraint violation: " + ", ".join(
            f"{k} {v:.3g}" for k, v in s["max_violation"].items()),
        f"infeasible agent-steps: {inf['count']} ({first}); solver failures: "
        f"{inf['solver_failures']}",
        f"tracking RMS over the second half: {s['tracking_rms_second_half']:.4f} from the "
        f"leader, {s['reachable_tracking_rms_second_half']:.4f} from the leader clipped to ±p",
        f"per-agent QP time: mean {s['qp_time_mean_s'] * 1e6:.2f} us, "
        f"max {s['qp_time_max_s'] * 1e6:.2f} us",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run the command line.

    Parameters
    ----------
    argv : list of str, optional
        Arguments (default: ``sys.argv[1:]``).

    Returns
    -------
    int
        Exit status.
    """
    from .scenarios import FIGURES, PAPER_CONTROLLER

    parser = argparse.ArgumentParser(prog="python -m safecbf", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    sim = sub.add_parser("simulate", help="simulate a paper scenario and print a summary")
    sim.add_argument("scenario", choices=FIGURES)
    sim.add_argument("--controller", choices=("clf", "qp1", "qp2"),
                     help="default: the controller of the paper's figure")
    sim.add_argument("--solver", choices=("exact", "clarabel"), default="exact")
    sim.add_argument("--on-infeasible", choices=("midpoint", "brake", "raise"),
                     default="midpoint")
    sim.add_argument("--T", type=float, help="horizon in seconds (default: the scenario's)")
    sim.add_argument("--dt", type=float, help="sampling period (default: the scenario's)")
    sim.add_argument("--out", help="write the result here (.npz and .json)")
    rep = sub.add_parser("report", help="execute the notebooks and build the HTML report")
    rep.add_argument("--out", default="reports/build", help="report directory")
    args = parser.parse_args(argv)

    try:
        if args.command == "simulate":
            from .scenarios import paper
            from .simulate import simulate

            sc = paper(args.scenario)
            changes = {k: getattr(args, k) for k in ("T", "dt") if getattr(args, k) is not None}
            if changes:
                sc = sc.replace(**changes)
            controller = args.controller or PAPER_CONTROLLER[args.scenario]
            result = simulate(sc, controller, solver=args.solver,
                              on_infeasible=args.on_infeasible)
            print(_fmt_summary(result.summary()))
            if args.out:
                print(f"wrote {result.save(args.out)}")
            return 0
        from .report import build_report

        build_report(args.out)
        return 0
    except SafeCBFError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
