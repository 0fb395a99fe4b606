"""Command line: ``python -m safecbf simulate fig3 --controller qp2`` and ``... report``."""

from __future__ import annotations

import argparse
import os
import signal
import sys
import traceback
from pathlib import Path

from .errors import ResultFileError, SafeCBFError, Terminated
from .files import check_destination, rescue_path

DESCRIPTION = """\
Safe consensus tracking with CLF/CBF quadratic programs: a reproduction of
Fu, Wen & Yu, IEEE TAC 68(12), 2023. Simulate one of the paper's scenarios,
sweep many scenarios, or build the reproduction report."""
EPILOG = """examples:
  python -m safecbf simulate fig3
  python -m safecbf simulate fig2 --controller qp1 --on-infeasible raise --out runs/fig2
  python -m safecbf simulate fig3 --solver clarabel --T 5 --out runs/fig3-clarabel
  python -m safecbf report
  python -m safecbf sweep sweep.toml --out table.csv
  python -m safecbf robustness --draws 1000 --out robustness.parquet
  python -m safecbf course --out course
  python -m safecbf grade submissions/ --out gradebook.csv
  python -m safecbf warm

Errors are reported in one line (exit status 2 for bad input or a failed run, 1 for an
unexpected error, 130 on Ctrl-C); --debug shows the traceback. A run that stops early
(an error, Ctrl-C) is saved to --out with the steps it completed."""


class OneLineParser(argparse.ArgumentParser):
    """An argument parser whose errors are one line."""

    def error(self, message):
        """Print one line and exit with status 2.

        Parameters
        ----------
        message : str
            What argparse found wrong.
        """
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _on_sigterm(signum, frame):
    raise Terminated("terminated")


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
        (f"per-agent QP time: mean {s['qp_time_mean_s'] * 1e6:.2f} us, "
         f"max {s['qp_time_max_s'] * 1e6:.2f} us" if s["solver"] == "clarabel" else
         f"wall time per simulated step: {s['step_time_mean_s'] * 1e6:.2f} us (the whole run "
         "compiled; single QPs are not timed: safecbf.control.step.time_qps times them)"),
    ]
    return "\n".join(lines)


def _whole_number(text: str) -> int:
    """Return ``text`` as a whole number >= 1, else refuse it (``--jobs``, ``--draws``)."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r}, expected a whole number >= 1")
    return value


def _build_parser() -> argparse.ArgumentParser:
    from .model.scenarios import FIGURES

    parser = OneLineParser(prog="python -m safecbf", description=DESCRIPTION, epilog=EPILOG,
                     formatter_class=argparse.RawDescriptionHelpFormatter)
    debug_help = "on an error, show the full traceback instead of one line"
    parser.add_argument("--debug", action="store_true", help=debug_help)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=OneLineParser,
                                metavar="{simulate,sweep,robustness,report,course,grade,warm}")
    sim = sub.add_parser(
        "simulate", help="simulate a paper scenario and print a summary",
        description="Simulate one of the paper's scenarios and print a summary; with --out, "
                    "save the result (or, if the run stops early, the steps it completed).")
    sim.add_argument("scenario", choices=FIGURES)
    sim.add_argument("--controller", choices=("clf", "qp1", "qp2", "qp2_sd"),
                     help="default: the controller of the paper's figure")
    sim.add_argument("--solver", choices=("exact", "clarabel"), default="exact",
                     help="exact: the closed form (fast); clarabel: cvxpy + Clarabel reference")
    sim.add_argument("--on-infeasible", choices=("midpoint", "brake", "raise"),
                     default="midpoint", help="what to apply where a QP has no solution")
    sim.add_argument("--T", type=float, help="horizon in seconds (default: the scenario's)")
    sim.add_argument("--dt", type=float, help="sampling period (default: the scenario's)")
    sim.add_argument("--steps", type=int, help="simulate only the first STEPS periods")
    sim.add_argument("--out", metavar="FILE_OR_DIR",
                     help="save the result to FILE (.npz appended when missing; an "
                          "existing directory gets SCENARIO_CONTROLLER.npz inside); checked "
                          "before the run starts; an existing file is replaced only if it is "
                          "a safecbf result")
    sim.add_argument("--force", action="store_true",
                     help="replace --out even if it is not a result safecbf wrote")
    sim.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                     help="report progress on stderr every few seconds (default: in a "
                          "terminal)")
    sim.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                     help=debug_help)
    swp = sub.add_parser(
        "sweep", help="run many scenarios described in a TOML or JSON file, write a table",
        description="Run a sweep described in a TOML or JSON file and write its table (one "
                    "row per scenario). The file names a paper scenario as 'base', optional "
                    "'overrides' (fields applied to it), 'ranges' (field -> list of values: a "
                    "grid; with 'n', field -> [low, high]: n uniform draws, with 'seed'), and "
                    "optionally 'controller', 'solver', 'workers'.")
    swp.add_argument("file", help="the sweep description (.toml or .json)")
    swp.add_argument("--out", required=True, metavar="TABLE",
                     help="table to write: .csv, or .parquet (needs pyarrow)")
    swp.add_argument("--force", action="store_true",
                     help="replace --out even if it is not a table safecbf wrote")
    swp.add_argument("--workers", type=int, help="local processes (default: the file's, "
                                                 "else every core)")
    swp.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                     help="report progress on stderr (default: in a terminal)")
    swp.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                     help=debug_help)
    rob = sub.add_parser(
        "robustness", help="does each claim survive the reconstruction? random scenarios",
        description="Draw scenarios in which every reconstructed parameter varies over a "
                    "defensible range (safecbf.study.robustness.RANGES), run the controllers each "
                    "claim needs, judge C2, C3, C5, C7, C8 in every scenario by the ledger's "
                    "criterion, print one line per claim and write the table (one row per "
                    "scenario).")
    rob.add_argument("--draws", type=_whole_number, default=1000,
                     help="scenarios to draw (5 simulations each; default 1000)")
    rob.add_argument("--seed", type=int, default=0, help="seed of the draws (default 0)")
    rob.add_argument("--out", required=True, metavar="TABLE",
                     help="table to write: .parquet (needs pyarrow) or .csv")
    rob.add_argument("--force", action="store_true",
                     help="replace --out even if it is not a table safecbf wrote")
    rob.add_argument("--workers", type=int, help="local processes (default: every core)")
    rob.add_argument("--T", type=float, default=50.0,
                     help="horizon in seconds (default 50, the paper's)")
    rob.add_argument("--after", type=float,
                     help="start of the tracking window in seconds (default 25, the ledger's)")
    rob.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                     help="report progress on stderr (default: in a terminal)")
    rob.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                     help=debug_help)
    rep = sub.add_parser("report", help="execute the notebooks and build the HTML report")
    rep.add_argument("--out", default="reports/build",
                     help="report directory: new, empty, or an earlier report (anything else "
                          "is refused); default reports/build")
    rep.add_argument("--teacher", action="store_true",
                     help="the teacher's edition: exercise answers shown (default: hidden)")
    rep.add_argument("--jobs", type=_whole_number, default=None,
                     help="notebooks run at once, each in its own kernel (default: one per "
                          "core)")
    rep.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                     help=debug_help)
    crs = sub.add_parser(
        "course", help="write the graded assignments: student/, autograder/, solutions/",
        description="Build the course from the notebooks as they are in the repository: "
                    "student notebooks (every graded answer replaced by a scaffold, public "
                    "tests and grader.check cells), autograder zips (hidden tests included; "
                    "for 'otter run' and Gradescope) and the teacher's solutions.")
    crs.add_argument("--out", default="course",
                     help="course directory: new, empty, or an earlier course (anything else "
                          "is refused); default course")
    crs.add_argument("--jobs", type=_whole_number, default=None,
                     help="notebooks assigned at once (default: one per core)")
    crs.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                     help=debug_help)
    grd = sub.add_parser(
        "grade", help="grade submitted notebooks locally, write one gradebook",
        description="Grade every notebook under SUBMISSIONS (one folder per student, or one "
                    "notebook per student) with 'otter run', one per core at a time, and "
                    "write a gradebook: one row per student, one column per question, with "
                    "totals and a message for a notebook that failed to run.")
    grd.add_argument("submissions", help="directory of submitted notebooks")
    grd.add_argument("--out", default="gradebook.csv",
                     help="gradebook CSV (an existing file is replaced only if it is a "
                          "gradebook); default gradebook.csv")
    grd.add_argument("--autograder", default="course/autograder",
                     help="the autograder zips 'course' wrote (default course/autograder)")
    grd.add_argument("--jobs", type=_whole_number, default=None,
                     help="submissions graded at once (default: one per core)")
    grd.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                     help=debug_help)
    wrm = sub.add_parser(
        "warm", help="compile every controller the notebooks use, into the disk cache",
        description="Compile the exact solver's run for every controller the notebooks use, "
                    "so that the first cell of a class (or a JupyterHub image) does not wait "
                    "20-40 s per controller. Prints one line per controller.")
    wrm.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                     help=debug_help)
    ker = sub.add_parser(
        "kernel", help="print the compiled module a controller runs, as Numba compiles it",
        description="Print the Python module generated for a controller's compiled step and "
                    "run (safecbf.control.compiled, safecbf.run.compiled): the templates with "
                    "every snippet line expanded, exactly as the cache holds it, so that it "
                    "can be read and diffed. Nothing is compiled.")
    ker.add_argument("--show", required=True, metavar="CONTROLLER",
                     help="a registered controller: clf, qp1, qp2, qp2_sd or one you added")
    ker.add_argument("--part", choices=("step", "run", "both"), default="both",
                     help="the step (one instant), the run (many steps), or both (default)")
    ker.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                     help=debug_help)
    return parser


def _save_partial(exc: BaseException, out, force: bool = False) -> str:
    """Save the run an exception carries to ``out``; return what happened, for the message."""
    part = getattr(exc, "partial_result", None)
    if part is None:
        return "before the first step, nothing to save" if isinstance(
            exc, KeyboardInterrupt) else ""
    done = int(part.w.shape[0])
    total = part.metadata.get("steps_requested", done)
    ran = f"{done} of {total} steps completed (t = {part.t[-1]:g} s)"
    if out is None:
        return f"{ran}, not saved (give --out FILE to keep a partial run)"
    if done == 0:
        return f"{ran}, nothing saved to {out}"
    try:
        path = part.save(out, overwrite=force)
    except ResultFileError as err:
        return f"{ran}; the partial run could not be saved: {err}"
    except KeyboardInterrupt:
        return f"{ran}; interrupted again while saving, {out} not written"
    return f"{ran}, saved to {path}"


def _simulate(args) -> int:
    from .model.scenarios import PAPER_CONTROLLER, paper
    from .run.driver import simulate
    from .run.result_file import check_writable

    sc = paper(args.scenario)
    changes = {k: getattr(args, k) for k in ("T", "dt") if getattr(args, k) is not None}
    if changes:
        sc = sc.replace(**changes)
    controller = args.controller or PAPER_CONTROLLER[args.scenario]
    target = args.out
    if target is not None and not target.strip():
        raise ResultFileError(f"--out {target!r}: expected a file or directory name",
                              target)
    if target and (Path(target).is_dir() or target.endswith(("/", os.sep))):  # a directory:
        # the run's own name inside it (created if missing, as any parent of FILE)
        target = Path(target) / f"{args.scenario}_{controller}.npz"
    if target is not None:  # the states record of the run, uncompressed: about the file
        from .control.rows import row_names
        from .run.result import recording_bytes

        need = recording_bytes(sc.n_agents, args.steps or sc.n_steps,
                               len(row_names(controller)), "states", 1, args.solver)
        out = check_writable(target, args.force, option="--out", force_option="--force",
                             need_bytes=need)
    else:
        out = None
    try:
        result = simulate(sc, controller, solver=args.solver,
                          on_infeasible=args.on_infeasible, steps=args.steps,
                          progress=args.progress)
    except BaseException as exc:
        if isinstance(exc, SystemExit):
            raise
        what = _save_partial(exc, out, args.force)
        tail = f"; {what}" if what else ""
        if args.debug:
            if what:
                print(f"({what})", file=sys.stderr)
            raise
        if isinstance(exc, KeyboardInterrupt):
            word = "terminated" if isinstance(exc, Terminated) else "interrupted"
            print(f"{word}{tail}", file=sys.stderr)
            return 143 if isinstance(exc, Terminated) else 130
        if isinstance(exc, SafeCBFError):
            print(f"error: {exc}{tail}", file=sys.stderr)
            return 2
        print(f"error: {type(exc).__name__}: {exc} (--debug shows the traceback){tail}",
              file=sys.stderr)
        return 1
    print(_fmt_summary(result.summary()))
    if out is not None:
        try:
            print(f"wrote {result.save(out, overwrite=args.force)}")
        except ResultFileError as exc:  # the run is done: keep it where it can be written
            rescue = rescue_path(out.name)
            try:
                result.save(rescue)
            except ResultFileError as again:
                raise ResultFileError(f"{exc}; nor could it be kept in {rescue}: {again}",
                                      out) from exc
            raise ResultFileError(f"{exc}; the result is in {rescue}", out) from exc
    return 0


#: The keys of a sweep file: what each holds (for the messages).
#: Bytes a sweep or robustness table takes per scenario, for the free-space check before a
#: sweep starts (a CSV row of a paper-size sweep measured 235 bytes; twice that, for wider
#: numbers and longer error messages).
TABLE_ROW_BYTES = 500

SWEEP_KEYS = {
    "base": "the name of a paper scenario (default fig3)",
    "overrides": "a table of Scenario fields applied to the base",
    "ranges": "a table: Scenario field -> list of values (a grid; with n, [low, high] "
              "draws uniformly, any other list picks one value)",
    "n": "a whole number of random draws >= 1",
    "seed": "the draws' seed, a whole number >= 0",
    "controller": "a controller's name (default: the base figure's)",
    "solver": "exact or clarabel (default exact)",
    "workers": "local processes, a whole number >= 1 (default: every core)",
}


def read_sweep_file(path) -> dict:
    """Read a sweep description (TOML or JSON) and build its scenarios.

    The file is a table (TOML) or an object (JSON) whose keys are those of
    :data:`SWEEP_KEYS`, each optional. Every key's type and range is checked, and the
    scenarios' memory estimated (:func:`safecbf.model.scenarios.vary`), before anything
    runs.

    Parameters
    ----------
    path : str or Path
        The file.

    Returns
    -------
    dict
        ``scenarios`` (list of Scenario), ``controller``, ``solver``, ``workers``.

    Raises
    ------
    ScenarioError
        If the file cannot be read or parsed, a key is unknown or holds a value of the wrong
        type or range, or it describes invalid scenarios or more than fit in memory; the
        one-line message starts with ``sweep file PATH:`` and names the key and the value.
    """
    import json
    import numbers

    import tomllib

    from .control.step import check_arguments
    from .errors import ScenarioError
    from .model.scenario import _show
    from .model.scenarios import FIGURES, PAPER_CONTROLLER, paper, vary

    p = Path(path)
    try:
        text = p.read_bytes()
        spec = tomllib.loads(text.decode()) if p.suffix.lower() == ".toml" else json.loads(text)
    except FileNotFoundError:
        raise ScenarioError(f"sweep file {p}: no such file", parameter="file") from None
    except (OSError, ValueError) as exc:
        raise ScenarioError(f"sweep file {p}: {type(exc).__name__}: {exc}",
                            parameter="file") from None

    def refuse(key, value, expected):
        raise ScenarioError(f"sweep file {p}: {key} = {_show(value)}, expected {expected}",
                            parameter=key)

    def whole(key, low):
        value = spec.get(key)
        if value is not None and (isinstance(value, bool)
                                  or not isinstance(value, numbers.Integral) or value < low):
            refuse(key, value, SWEEP_KEYS[key])
        return value

    if not isinstance(spec, dict):
        raise ScenarioError(f"sweep file {p} holds {_show(spec)}, expected a table of keys "
                            f"(TOML) or an object (JSON) with keys among {sorted(SWEEP_KEYS)}",
                            parameter="file")
    unknown = sorted(set(spec) - set(SWEEP_KEYS))
    if unknown:
        raise ScenarioError(f"sweep file {p}: unknown key(s) {unknown}; the keys are "
                            f"{sorted(SWEEP_KEYS)}", parameter=unknown[0])
    base_name = spec.get("base", "fig3")
    if not isinstance(base_name, str) or base_name not in FIGURES:
        refuse("base", base_name, f"one of {list(FIGURES)}")
    overrides = spec.get("overrides") or {}
    if not isinstance(overrides, dict):
        refuse("overrides", overrides, SWEEP_KEYS["overrides"])
    ranges = spec.get("ranges") or {}
    if not isinstance(ranges, dict):
        refuse("ranges", ranges, SWEEP_KEYS["ranges"])
    for key, values in ranges.items():
        if not isinstance(values, list) or not values:
            refuse(f"ranges.{key}", values, "a non-empty list of values")
    n, seed, workers = whole("n", 1), whole("seed", 0), whole("workers", 1)
    for key in ("controller", "solver"):
        if key in spec and not isinstance(spec[key], str):
            refuse(key, spec[key], SWEEP_KEYS[key])
    controller = spec.get("controller", PAPER_CONTROLLER.get(base_name, "qp2"))
    solver = spec.get("solver", "exact")
    try:
        base = paper(base_name)
        check_arguments(base, controller, solver, "midpoint")
        try:
            base = base.replace(**overrides)
        except ScenarioError as exc:
            raise ScenarioError(f"overrides: {exc}", parameter=exc.parameter,
                                agent=exc.agent) from None
        pairs = {k: (tuple(v) if n is not None and len(v) == 2
                     and all(isinstance(x, int | float) and not isinstance(x, bool) for x in v)
                     else v)
                 for k, v in ranges.items()}
        scenarios = vary(base, n=n, seed=seed, **pairs)
    except ScenarioError as exc:
        message = str(exc)
        if message.startswith(f"sweep file {p}: "):
            raise
        message = message.removeprefix("vary: ")
        if exc.parameter in ranges and message.startswith(f"{exc.parameter} = "):
            message = f"ranges.{message}"  # the key as the file spells it
        raise ScenarioError(f"sweep file {p}: {message}", parameter=exc.parameter,
                            agent=exc.agent) from None
    return {"scenarios": scenarios, "controller": controller, "solver": solver,
            "workers": workers}


def _check_table_name(out: str) -> str | None:
    """Return why ``out`` cannot be written as a table, or None."""
    if not out.lower().endswith((".csv", ".parquet")):
        return f"--out {out}: expected a .csv or .parquet file name"
    if out.lower().endswith(".parquet"):
        try:
            import pyarrow  # noqa: F401
        except ImportError:
            return ("writing Parquet needs pyarrow, which is not installed (pip install "
                    "pyarrow); or write a .csv table")
    return None


def _is_table(path: Path) -> bool:
    """Return whether ``path`` is a sweep or robustness table safecbf wrote (its columns)."""
    try:
        if path.suffix.lower() == ".parquet":
            import pyarrow.parquet as pq

            names = pq.read_schema(path).names
        else:
            with open(path, encoding="utf-8", errors="replace") as f:
                names = f.readline().rstrip("\r\n").split(",")
    except Exception:  # unreadable, foreign: not ours
        return False
    return any(n.endswith("max_position_excess") for n in names) and \
        any(n == "error" or n.endswith("_error") for n in names)


def _partial_path(out: str) -> str:
    """Return where an interrupted sweep's rows go: beside the table, never over a user's file."""
    path = Path(out)
    candidate, k = path.with_name(f"{path.stem}.partial{path.suffix}"), 1
    while candidate.exists() and not _is_table(candidate):
        candidate = path.with_name(f"{path.stem}.partial-{k}{path.suffix}")
        k += 1
    return str(candidate)


def _write_table(table, out: str, complete: bool = True) -> None:
    """Write ``table`` to ``out`` atomically (a partial one with its scenarios' positions)."""
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        if out.lower().endswith(".parquet"):
            table.to_parquet(tmp, index=not complete)
        else:
            table.to_csv(tmp, index=not complete, index_label=None if complete else "scenario")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _sweep(args) -> int:
    from .run.sweeps import sweep

    out = args.out
    problem = _check_table_name(out)
    if problem:
        print(f"error: {problem}", file=sys.stderr)
        return 2
    spec = read_sweep_file(args.file)
    check_destination(out, _is_table, "sweep table", args.force,
                      need_bytes=TABLE_ROW_BYTES * len(spec["scenarios"]))
    workers = args.workers or spec["workers"]
    try:
        table = sweep(spec["scenarios"], spec["controller"], spec["solver"], workers=workers,
                      progress=args.progress)
    except BaseException as exc:  # Ctrl-C included: keep the finished rows
        part = getattr(exc, "partial_result", None)
        if part is not None and len(part):  # next to the table, never over a complete one
            partial = _partial_path(out)
            try:
                _write_table(part, partial, complete=False)
            except OSError:  # the folder filled up or went away meanwhile: rows kept anyway
                partial = str(rescue_path(Path(partial).name))
                _write_table(part, partial, complete=False)
            print(f"{len(part)} of {len(spec['scenarios'])} scenarios finished, saved to "
                  f"{partial} (column 'scenario': their positions in the sweep)",
                  file=sys.stderr)
        raise
    try:
        _write_table(table, out)
    except Exception as exc:  # the sweep ran: keep its rows whatever the writer says
        rescue = str(rescue_path(f"{Path(out).stem}.unsaved.csv"))
        _write_table(table, rescue)
        raise SafeCBFError(f"could not write {out} ({type(exc).__name__}: {exc}); the table "
                           f"is in {rescue}") from exc
    failed = int(table["error"].notna().sum())
    print(f"wrote {out}: {len(table)} scenarios ({failed} failed) in "
          f"{table.attrs['wall_s']:.1f} s with {table.attrs['workers']} worker(s)")
    return 0


def _robustness(args) -> int:
    from .study import robustness

    problem = _check_table_name(args.out)
    if problem:
        print(f"error: {problem}", file=sys.stderr)
        return 2
    check_destination(args.out, _is_table, "robustness table", args.force,
                      need_bytes=TABLE_ROW_BYTES * args.draws)
    table = robustness.study(args.draws, seed=args.seed, workers=args.workers,
                             progress=args.progress, T=args.T, after=args.after)
    summary = robustness.summarize(table, robustness.verdicts_of(table))
    print(robustness.VERDICT_RULE)
    print(robustness.INFLUENCE_RULE)
    print("\n".join(robustness.summary_lines(summary)))
    _write_table(table, args.out)
    print(f"wrote {args.out}: {len(table)} scenarios, {table.attrs['simulations']} "
          f"simulations in {table.attrs['wall_s']:.1f} s")
    return 0


def _report(args) -> int:
    from .pages.report import build_report

    try:
        build_report(args.out, edition="teacher" if args.teacher else "student",
                     jobs=args.jobs)
    except KeyboardInterrupt as exc:
        if args.debug:
            raise
        # build_report said "interrupted" (or "terminated") and that the previous report is kept
        return 143 if isinstance(exc, Terminated) else 130
    return 0


def _course(args) -> int:
    from .pages.course import build_course

    build_course(args.out, jobs=args.jobs)
    return 0


def _grade(args) -> int:
    from .pages.course import grade

    # A closed terminal ends the grading as SIGTERM does: every grader stopped, rows kept.
    try:
        previous = signal.signal(signal.SIGHUP, _on_sigterm)
    except ValueError:  # not the main thread
        previous = None
    try:
        table = grade(args.submissions, args.out, autograder=args.autograder, jobs=args.jobs)
    except KeyboardInterrupt as exc:
        if args.debug:
            raise
        return 143 if isinstance(exc, Terminated) else 130  # grade said what it kept
    finally:
        if previous is not None:
            signal.signal(signal.SIGHUP, previous)
    failed = int((table["messages"] != "").sum())
    print(f"wrote {args.out}: {len(table)} students"
          + (f", {failed} with a message" if failed else ""))
    return 0


def _warm(args) -> int:
    from .pages.course import warm

    warm()
    return 0


def _kernel(args) -> int:
    from .control import codegen
    from .control import compiled as step
    from .control.rows import CONTROLLERS, check_controller
    from .run import compiled as run

    controller = check_controller(args.show)
    rows = CONTROLLERS[controller].rows
    parts = [("step", step), ("run", run)]
    for kind, module in parts if args.part == "both" else [p for p in parts if p[0] == args.part]:
        text = module.module_text()
        name = codegen.module_name(kind, controller, text, (rows, *module.ROOTS))
        print(f"# === the compiled {kind} of {controller!r}: {module.__name__} generates it; "
              f"ROWS is {rows.__module__}.{rows.__qualname__}\n"
              f"# === cached as {codegen.cache_dir() / (name + '.py')}")
        print(text)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run the command line.

    Parameters
    ----------
    argv : list of str, optional
        Arguments (default: ``sys.argv[1:]``).

    Returns
    -------
    int
        Exit status: 0 success, 1 unexpected error, 2 bad input or a failed run, 130 on
        Ctrl-C, 143 on SIGTERM.
    """
    args = _build_parser().parse_args(argv)
    try:
        previous = signal.signal(signal.SIGTERM, _on_sigterm)
    except ValueError:  # not the main thread: leave signals alone
        previous = None
    try:
        if args.command == "simulate":
            return _simulate(args)
        if args.command == "sweep":
            return _sweep(args)
        if args.command == "robustness":
            return _robustness(args)
        if args.command in ("course", "grade", "warm", "kernel"):
            return {"course": _course, "grade": _grade, "warm": _warm,
                    "kernel": _kernel}[args.command](args)
        return _report(args)
    except KeyboardInterrupt as exc:
        if args.debug:
            raise
        terminated = isinstance(exc, Terminated)
        print("terminated" if terminated else "interrupted", file=sys.stderr)
        return 143 if terminated else 130
    except SafeCBFError as exc:
        if args.debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # unexpected: one line, the traceback on request
        if args.debug:
            raise
        where = traceback.extract_tb(exc.__traceback__)[-1]
        print(f"error: {type(exc).__name__}: {exc} (at {where.name}, line {where.lineno} of "
              f"{where.filename.rsplit('/', 1)[-1]}; --debug shows the traceback)",
              file=sys.stderr)
        return 1
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
