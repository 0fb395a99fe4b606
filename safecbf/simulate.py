r"""Sampled-data simulation of the multi-agent system under a QP controller.

At every sampling instant :math:`t_k = k\,\Delta t` each agent solves its QP; the input is
held over :math:`[t_k, t_{k+1})` (zero-order hold) and the true plant
:math:`m_i \ddot x_{i1} = u_i` (or the model, :math:`\ddot x_{i1} = g_i u_i + \hat f_i`, when
``true_mass`` is ``None``) is integrated exactly: with a constant input the acceleration is
constant over the period.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import platform
import secrets
import sys
import time
import warnings
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import constraints as C
from .control import StepController
from .errors import ResultFileError, ScenarioError
from .qp import INFEASIBLE, SOLVER_FAILURE, active_rows, row_names
from .scenario import LEADER_CHECK_POINTS, Scenario, _positive_scalar, check_eps, check_memory

__all__ = [
    "FORMAT_VERSION", "SimulationResult", "arrays_checksum", "check_writable", "is_result_file",
    "recording_bytes", "result_path", "simulate", "simulate_desired_dynamics", "versions",
]


def versions() -> dict:
    """Versions of Python, the platform and the packages a run depends on.

    Returns
    -------
    dict
        Name -> version string.
    """
    import importlib.metadata as md

    out = {"python": sys.version.split()[0], "platform": platform.platform()}
    for pkg in ("safecbf", "numpy", "numba", "scipy", "cvxpy", "clarabel", "matplotlib"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


@dataclass
class SimulationResult:
    """Everything one simulation recorded.

    Arrays indexed by sample have ``n + 1`` rows (states at :math:`t_0..t_n`); arrays
    indexed by step have ``n`` rows (inputs applied over :math:`[t_k, t_{k+1})`).

    Attributes
    ----------
    t : ndarray, shape (n + 1,)
        Sampling instants.
    x1, x2 : ndarray, shape (n + 1, N)
        Positions and velocities.
    leader, leader_velocity : ndarray, shape (n + 1,)
        The leader's true position and velocity.
    w, u, delta : ndarray, shape (n, N)
        Transformed input, applied input :math:`u = w/g`, CLF slack.
    status : ndarray of int8, shape (n, N)
        0 optimal, 1 infeasible, 2 solver failure.
    rows_a, rows_b : ndarray, shape (n, R, N)
        The CBF/input rows ``rows_a * w + rows_b >= 0`` of every step (names in
        ``row_names``); :attr:`active` and :meth:`row_margins` derive from them.
    lower, upper : ndarray, shape (n, N)
        The interval of ``w`` the rows allowed.
    step_time : ndarray, shape (n,)
        Wall time of each control step (all agents).
    qp_time : ndarray, shape (n, N)
        Wall time per agent-QP.
    p, v, q, gamma : ndarray, shape (N,)
        Bounds used to compute barrier values and violations.
    controller, solver, on_infeasible : str
        How the run was made.
    row_names : tuple of str
        Names of the rows of ``active``.
    metadata : dict
        Scenario description, provenance, versions, wall time of the run, and
        ``setup_time_s``: building the controller (compiling the exact step or the cvxpy
        problem), which no step time includes.
    """

    t: np.ndarray
    x1: np.ndarray
    x2: np.ndarray
    leader: np.ndarray
    leader_velocity: np.ndarray
    w: np.ndarray
    u: np.ndarray
    delta: np.ndarray
    status: np.ndarray
    rows_a: np.ndarray
    rows_b: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    step_time: np.ndarray
    qp_time: np.ndarray
    p: np.ndarray
    v: np.ndarray
    q: np.ndarray
    gamma: np.ndarray
    controller: str
    solver: str
    on_infeasible: str
    row_names: tuple
    metadata: dict = field(default_factory=dict)

    _ARRAYS = ("t", "x1", "x2", "leader", "leader_velocity", "w", "u", "delta", "status",
               "rows_a", "rows_b", "lower", "upper", "step_time", "qp_time", "p", "v", "q", "gamma")

    # ----------------------------------------------------------------- derived quantities
    @property
    def n_agents(self) -> int:
        """Number of agents N."""
        return self.x1.shape[1]

    @property
    def feasible(self) -> np.ndarray:
        """Boolean mask, shape (n, N): the agent's QP was solved at that step."""
        return self.status == 0

    @property
    def active(self) -> np.ndarray:
        """Rows holding with equality at the applied input, shape (n, R, N)."""
        return active_rows(self.rows_a, self.rows_b, self.w, self.status)

    def row_margins(self) -> np.ndarray:
        """Value of every row at the applied input (negative: violated), shape (n, R, N).

        Returns
        -------
        ndarray
        """
        return self.rows_a * self.w[:, None, :] + self.rows_b

    @property
    def h_s(self) -> np.ndarray:
        """Velocity barrier :math:`v^2 - x_2^2`, shape (n + 1, N)."""
        return C.velocity_barrier(self.x2, self.v)

    @property
    def h_r(self) -> np.ndarray:
        """Position barrier :math:`p^2 - x_1^2`, shape (n + 1, N)."""
        return C.position_barrier(self.x1, self.p)

    @property
    def h_r_plus(self) -> np.ndarray:
        """Braking barrier :math:`h^+`, shape (n + 1, N)."""
        return C.h_r_plus(self.x1, self.x2, self.p, self.gamma)

    @property
    def h_r_minus(self) -> np.ndarray:
        """Braking barrier :math:`h^-`, shape (n + 1, N)."""
        return C.h_r_minus(self.x1, self.x2, self.p, self.gamma)

    @property
    def tracking_error(self) -> np.ndarray:
        r"""Tracking errors :math:`x_{i1} - x_{01}`, shape (n + 1, N)."""
        return self.x1 - self.leader[:, None]

    @property
    def reachable_tracking_error(self) -> np.ndarray:
        r"""Errors from the nearest position each agent may take, shape (n + 1, N).

        .. math::

            x_{i1} - \operatorname{clip}(x_{01}, -p_i, p_i)

        Where the leader leaves an agent's box, no safe controller can follow it, and the
        plain :attr:`tracking_error` has a floor that says nothing about the controller
        (0.55 RMS for the paper's leader :math:`4\cos(0.2t)` and :math:`p = 3`). This error
        is zero when the agent waits at the bound nearest the leader.
        """
        reachable = np.clip(self.leader[:, None], -self.p, self.p)
        return self.x1 - reachable

    def violations(self, rtol: float = 1e-12) -> dict:
        """Largest excess over each bound, per agent (0 where the bound always held).

        Parameters
        ----------
        rtol : float
            Round-off allowance relative to the bound: ``u = w / g`` with ``w = q g``
            gives ``q`` only to within a few ulps, which is not a violation.

        Returns
        -------
        dict
            ``"position"``, ``"velocity"``, ``"input"`` -> ndarray, shape (N,).
        """
        def excess(x, bound):
            if x.shape[0] == 0:
                return np.zeros(bound.shape)
            over = np.max(np.abs(x) - bound, axis=0)
            return np.where(over > rtol * bound, over, 0.0)

        return {"position": excess(self.x1, self.p), "velocity": excess(self.x2, self.v),
                "input": excess(self.u, self.q)}

    def infeasible_steps(self) -> dict:
        """Count and first occurrence of steps without a QP solution.

        Returns
        -------
        dict
            ``count`` (agent-steps), ``per_agent`` (list), ``first_time`` (s or None),
            ``first_agents`` (zero-based indices at the first time), ``solver_failures``.
        """
        bad = self.status != 0
        steps = np.flatnonzero(bad.any(axis=1))
        first = int(steps[0]) if steps.size else None
        return {
            "count": int(bad.sum()),
            "per_agent": bad.sum(axis=0).astype(int).tolist(),
            "first_time": None if first is None else float(self.t[first]),
            "first_agents": [] if first is None else np.flatnonzero(bad[first]).tolist(),
            "solver_failures": int((self.status == SOLVER_FAILURE).sum()),
            "infeasible": int((self.status == INFEASIBLE).sum()),
        }

    def tracking_rms(self, after: float | None = None, relative_to: str = "leader") -> float:
        """RMS tracking error over all agents for ``t >= after`` (default: second half).

        Parameters
        ----------
        after : float, optional
            Start of the window in seconds.
        relative_to : {"leader", "reachable"}
            ``"leader"``: :attr:`tracking_error`; ``"reachable"``: the distance to the leader
            saturated to each agent's position bound (:attr:`reachable_tracking_error`).

        Returns
        -------
        float

        Raises
        ------
        ScenarioError
            If ``relative_to`` is not one of the two choices.
        """
        errors = {"leader": "tracking_error", "reachable": "reachable_tracking_error"}
        if relative_to not in errors:
            raise ScenarioError(f"relative_to = {relative_to!r}, expected one of "
                                f"{sorted(errors)}", parameter="relative_to")
        after = self.t[-1] / 2 if after is None else after
        err = getattr(self, errors[relative_to])[self.t >= after]
        return float(np.sqrt(np.mean(err**2))) if err.size else float("nan")

    def input_total_variation(self) -> np.ndarray:
        r"""Total variation :math:`\sum_k |u_{k+1} - u_k|` of each agent's input, shape (N,).

        Returns
        -------
        ndarray
        """
        return np.abs(np.diff(self.u, axis=0)).sum(axis=0)

    def input_reversals(self, atol: float = 1e-9) -> np.ndarray:
        r"""How often each agent's input changes direction, shape (N,): a chattering count.

        The number of sign changes in the sequence of input increments
        :math:`u_{k+1} - u_k`, skipping increments of size ``atol`` or less (a held or
        saturated input does not count). A smooth input reverses a few times per swing of
        the leader; a chattering one about every other step.

        Parameters
        ----------
        atol : float
            Increments at most this large are skipped.

        Returns
        -------
        ndarray of int, shape (N,)
        """
        du = np.diff(self.u, axis=0)
        counts = []
        for column in du.T:  # post-processing, once per agent
            signs = np.sign(column[np.abs(column) > atol])
            counts.append(int(np.count_nonzero(signs[1:] != signs[:-1])))
        return np.array(counts, dtype=int)

    def summary(self) -> dict:
        """Headline numbers of the run (JSON-serialisable).

        Returns
        -------
        dict
        """
        viol = self.violations()
        qp = self.qp_time[self.qp_time > 0] if self.qp_time.size else self.qp_time
        return {
            "scenario": self.metadata.get("scenario", {}).get("name"),
            "controller": self.controller, "solver": self.solver,
            "steps": int(self.w.shape[0]), "T": float(self.t[-1]),
            "max_abs_x1": np.abs(self.x1).max(axis=0).tolist(),
            "violations": {k: v.tolist() for k, v in viol.items()},
            "max_violation": {k: float(v.max()) for k, v in viol.items()},
            "infeasible": self.infeasible_steps(),
            "tracking_rms_second_half": self.tracking_rms(),
            "reachable_tracking_rms_second_half": self.tracking_rms(relative_to="reachable"),
            "input_total_variation": self.input_total_variation().tolist(),
            "input_reversals": self.input_reversals().tolist(),
            "step_time_mean_s": float(self.step_time.mean()) if self.step_time.size else 0.0,
            "qp_time_mean_s": float(qp.mean()) if qp.size else 0.0,
            "qp_time_max_s": float(qp.max()) if qp.size else 0.0,
            "wall_time_s": self.metadata.get("wall_time_s"),
        }

    # ----------------------------------------------------------------- persistence
    def save(self, path) -> Path:
        """Write the result to one self-describing ``.npz`` file, atomically.

        The file is a zip archive: ``safecbf.json`` (the format, its version, the checksum,
        the name, dtype and shape of every array, how the run was made, its metadata and
        summary) and one ``.npy`` member per array. The checksum is the sha256 of, for each
        array in name order, ``name``, ``dtype.str``, ``shape`` and the array's bytes (see
        :func:`arrays_checksum`). The file is written under a temporary name in the same
        directory and renamed into place, so a save that fails (a full disk, Ctrl-C) leaves
        the previous file, if any, as it was.

        Parameters
        ----------
        path : str or Path
            Target file. ``"x"`` and ``"x.npz"`` both write ``x.npz``; any other suffix gets
            ``.npz`` appended, except ``.json``, which is refused (the metadata lives inside
            the ``.npz``). Missing parent directories are created.

        Returns
        -------
        Path
            The ``.npz`` written.

        Raises
        ------
        ResultFileError
            If the target is a directory, an existing file that is not a safecbf result (it
            is never overwritten), cannot be written, or the metadata holds something JSON
            cannot store (checked before anything is written).
        """
        path = result_path(path)
        _check_replaceable(path)
        arrays = {k: np.ascontiguousarray(getattr(self, k)) for k in self._ARRAYS}
        header = self._header(arrays, path)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ResultFileError(f"cannot write {path}: {exc.strerror or exc} "
                                  f"({exc.filename or path.parent})", path) from exc
        tmp = path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}.tmp")
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
            with os.fdopen(fd, "wb") as f:
                with zipfile.ZipFile(f, "w", compression=zipfile.ZIP_DEFLATED,
                                     compresslevel=COMPRESS_LEVEL, allowZip64=True) as zf:
                    zf.writestr(HEADER, header)
                    for name, arr in arrays.items():
                        _write_array(zf, f"{name}.npy", arr)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException as exc:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            if isinstance(exc, OSError):
                raise ResultFileError(
                    f"cannot write {path}: {exc.strerror or exc}; "
                    f"{'the previous file is unchanged' if path.exists() else 'nothing written'}",
                    path) from exc
            raise
        _fsync_directory(path.parent)
        return path

    def _header(self, arrays: dict, path: Path) -> str:
        header = {
            "format": FORMAT, "format_version": FORMAT_VERSION,
            "checksum": arrays_checksum(arrays),
            "arrays": {k: {"dtype": a.dtype.str, "shape": list(a.shape)}
                       for k, a in arrays.items()},
            "controller": self.controller, "solver": self.solver,
            "on_infeasible": self.on_infeasible, "row_names": list(self.row_names),
            "metadata": self.metadata, "summary": self.summary(),
        }
        try:
            return json.dumps(header, indent=1, default=_json_default)
        except (TypeError, ValueError) as exc:
            raise ResultFileError(
                f"cannot save {path}: the result's metadata holds data JSON cannot store "
                f"({exc}); keep only str, numbers, bools, None, lists and dicts in metadata "
                "(nothing was written)", path) from None

    @classmethod
    def load(cls, path) -> SimulationResult:
        """Read a result written by :meth:`save`.

        Parameters
        ----------
        path : str or Path
            The file, with or without its ``.npz`` suffix.

        Returns
        -------
        SimulationResult

        Raises
        ------
        ResultFileError
            Naming the file and what is wrong: not found, a directory, not a safecbf result
            (a text file, a foreign ``.npz``), truncated or corrupted (a bad zip, a bad
            CRC), written by a newer safecbf (format version above
            :data:`FORMAT_VERSION`), missing arrays or keys, or arrays whose checksum does
            not match the one recorded at save time.
        """
        path = _find_result(path)
        try:
            zf = zipfile.ZipFile(path)
        except zipfile.BadZipFile:
            with open(path, "rb") as f:
                start = f.read(4)
            if start.startswith(b"PK"):
                raise ResultFileError(f"{path} is truncated or corrupted: its zip archive "
                                      "cannot be opened", path) from None
            raise ResultFileError(f"{path} is not a safecbf result: not an .npz (zip) "
                                  f"archive (it starts with {start!r})", path) from None
        except OSError as exc:
            raise ResultFileError(f"cannot read {path}: {exc.strerror or exc}", path) from exc
        with zf:
            names = set(zf.namelist())
            if HEADER not in names:
                return cls._load_legacy(path, zf, names)
            try:
                header = json.loads(zf.read(HEADER).decode("utf-8"))
            except _CORRUPT as exc:
                raise ResultFileError(f"{path} is corrupted: its {HEADER} cannot be read "
                                      f"({exc})", path) from None
            cls._check_header(path, header)
            arrays = {}
            for name in cls._ARRAYS:
                member = f"{name}.npy"
                entry = header["arrays"].get(name)
                if member not in names or not isinstance(entry, dict):
                    raise ResultFileError(f"{path} is incomplete: the array {name!r} is "
                                          "missing", path)
                arr = _read_array(path, zf, member)
                if arr.dtype.str != entry.get("dtype") or list(arr.shape) != entry.get("shape"):
                    raise ResultFileError(
                        f"{path} is inconsistent: {name} is {arr.dtype.str} {arr.shape} but the "
                        f"header says {entry.get('dtype')} {entry.get('shape')}", path)
                arrays[name] = arr
        checksum = arrays_checksum(arrays)
        if checksum != header["checksum"]:
            raise ResultFileError(
                f"{path}: checksum mismatch (the arrays hash to {checksum[:19]}..., the file "
                f"records {str(header['checksum'])[:19]}...): the arrays are not the ones "
                "saved with this metadata", path)
        return cls(**arrays, controller=header["controller"], solver=header["solver"],
                   on_infeasible=header["on_infeasible"],
                   row_names=tuple(header["row_names"]), metadata=header["metadata"])

    @staticmethod
    def _check_header(path: Path, header) -> None:
        if not isinstance(header, dict) or header.get("format") != FORMAT:
            raise ResultFileError(f"{path} is not a safecbf result: its {HEADER} does not "
                                  f"declare format {FORMAT!r}", path)
        version = header.get("format_version")
        if not isinstance(version, int) or isinstance(version, bool) or version < 1:
            raise ResultFileError(f"{path}: format_version = {version!r} in {HEADER}, expected "
                                  "a positive integer", path)
        if version > FORMAT_VERSION:
            raise ResultFileError(
                f"{path} was written in result format version {version} by a newer safecbf; "
                f"this one reads up to version {FORMAT_VERSION}: upgrade safecbf to load it",
                path)
        missing = [k for k in HEADER_KEYS if k not in header]
        if missing:
            raise ResultFileError(f"{path} is incomplete: {HEADER} lacks {missing}", path)
        if not isinstance(header["arrays"], dict):
            raise ResultFileError(f"{path}: 'arrays' in {HEADER} is not a mapping", path)

    @classmethod
    def _load_legacy(cls, path: Path, zf: zipfile.ZipFile, names: set) -> SimulationResult:
        """Read the first format: arrays in the ``.npz``, metadata in a ``.json`` beside it."""
        sidecar = path.with_suffix(".json")
        wanted = {f"{k}.npy" for k in cls._ARRAYS}
        if not wanted <= names or not sidecar.is_file():
            shown = ", ".join(sorted(names)[:6]) + (", ..." if len(names) > 6 else "")
            raise ResultFileError(f"{path} is not a safecbf result: a zip archive without "
                                  f"{HEADER} (it holds {shown or 'nothing'})", path)
        try:
            meta = json.loads(sidecar.read_text())
            fields = {k: meta[k] for k in ("controller", "solver", "on_infeasible",
                                           "row_names", "metadata")}
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ResultFileError(f"{path}: its metadata file {sidecar} (first format) cannot "
                                  f"be read: {type(exc).__name__}: {exc}", path) from None
        arrays = {k: _read_array(path, zf, f"{k}.npy") for k in cls._ARRAYS}
        warnings.warn(f"{path} is in safecbf's first result format (metadata in {sidecar.name}, "
                      "no checksum); save it again to get one self-checking file",
                      stacklevel=3)
        fields["row_names"] = tuple(fields["row_names"])
        return cls(**arrays, **fields)


#: The ``format`` a result file's header declares, and the newest version this code reads.
FORMAT = "safecbf.SimulationResult"
FORMAT_VERSION = 1
#: The archive member that holds the header (JSON).
HEADER = "safecbf.json"
HEADER_KEYS = ("checksum", "arrays", "controller", "solver", "on_infeasible", "row_names",
               "metadata")
#: zlib level of the archive members: 1 is several times faster than 6 on these arrays and
#: compresses them almost as well.
COMPRESS_LEVEL = 1
_CORRUPT = (zipfile.BadZipFile, zlib.error, EOFError, ValueError, UnicodeDecodeError,
            OSError, KeyError)


def arrays_checksum(arrays: dict) -> str:
    """Return the checksum a result file records: sha256 over its arrays, in name order.

    Parameters
    ----------
    arrays : dict of str to ndarray
        Name -> array.

    Returns
    -------
    str
        ``"sha256:"`` and the hex digest of, for each array, its name, ``dtype.str``, shape
        and C-order bytes.
    """
    h = hashlib.sha256()
    for name in sorted(arrays):
        arr = np.ascontiguousarray(arrays[name])
        h.update(f"{name}\0{arr.dtype.str}\0{arr.shape}\0".encode())
        h.update(memoryview(arr).cast("B") if arr.size else b"")
    return "sha256:" + h.hexdigest()


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray) and obj.dtype.kind in "biuf":
        return obj.tolist()
    raise TypeError(f"{type(obj).__name__} {obj!r:.60}")


def _write_array(zf: zipfile.ZipFile, member: str, arr: np.ndarray) -> None:
    """Write one array as an ``.npy`` member (the writer a failing-save test replaces)."""
    with zf.open(member, "w", force_zip64=True) as f:
        np.lib.format.write_array(f, arr, allow_pickle=False)


def _read_array(path: Path, zf: zipfile.ZipFile, member: str) -> np.ndarray:
    try:
        with zf.open(member) as f:
            return np.lib.format.read_array(f, allow_pickle=False)
    except _CORRUPT as exc:
        raise ResultFileError(f"{path} is truncated or corrupted: member {member} cannot be "
                              f"read ({type(exc).__name__}: {exc})", path) from None


def _fsync_directory(directory: Path) -> None:
    """Make a rename durable (best effort: not every system can open a directory)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def result_path(path) -> Path:
    """Return the file :meth:`SimulationResult.save` writes for ``path``.

    Parameters
    ----------
    path : str or Path
        ``"x"``, ``"x.npz"`` (both give ``x.npz``) or another suffix (``.npz`` appended).

    Returns
    -------
    Path

    Raises
    ------
    ResultFileError
        If ``path`` is not a str or Path, names no file, or ends in ``.json``.
    """
    if not isinstance(path, str | os.PathLike):
        raise ResultFileError(f"path = {path!r}, expected a file name (str or Path)", path)
    p = Path(path)
    if p.name in ("", ".", ".."):
        raise ResultFileError(f"{str(path)!r} names no file, expected a file name such as "
                              "run.npz", path)
    if p.suffix.lower() == ".json":
        raise ResultFileError(
            f"{p}: a result is saved as one .npz file (its metadata is inside it); save to "
            f"{p.with_suffix('.npz')} or give the name without a suffix", p)
    if p.suffix.lower() != ".npz":
        p = p.with_name(p.name + ".npz")
    return p


def _find_result(path) -> Path:
    if not isinstance(path, str | os.PathLike):
        raise ResultFileError(f"path = {path!r}, expected a file name (str or Path)", path)
    p = Path(path)
    tried = [p] if p.suffix.lower() == ".npz" or not p.name else [
        p, p.with_name(p.name + ".npz")]
    for candidate in tried:
        if candidate.is_file():
            return candidate
    if p.is_dir():
        raise ResultFileError(f"{p} is a directory, expected a result file (.npz)", p)
    raise ResultFileError(f"no result file {' or '.join(str(c) for c in tried)}: not found", p)


def is_result_file(path) -> bool:
    """Whether ``path`` is a file :meth:`SimulationResult.save` may replace.

    Parameters
    ----------
    path : str or Path
        An existing file.

    Returns
    -------
    bool
        True for a safecbf result (either format), False for anything else.
    """
    try:
        with zipfile.ZipFile(path) as zf:
            names = set(zf.namelist())
    except (zipfile.BadZipFile, OSError):
        return False
    if HEADER in names:
        return True
    legacy = {f"{k}.npy" for k in SimulationResult._ARRAYS}
    return legacy <= names and Path(path).with_suffix(".json").is_file()


def _check_replaceable(path: Path) -> None:
    if path.is_dir():
        raise ResultFileError(f"{path} is a directory; give a file name such as "
                              f"{path / 'run.npz'}", path)
    if path.exists() and not is_result_file(path):
        raise ResultFileError(
            f"{path} exists and is not a safecbf result; not overwriting it: choose another "
            "name or move that file away", path)


def check_writable(path) -> Path:
    """Check, before a run, that :meth:`SimulationResult.save` can write ``path``.

    Creates nothing but a probe file, removed at once, in the nearest existing directory.

    Parameters
    ----------
    path : str or Path
        Where the result will be saved (as for :meth:`SimulationResult.save`).

    Returns
    -------
    Path
        The ``.npz`` file that will be written.

    Raises
    ------
    ResultFileError
        If the name is refused, names a directory or a file that is not a safecbf result,
        or no file can be created there.
    """
    p = result_path(path)
    _check_replaceable(p)
    ancestor = p.parent
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise ResultFileError(f"cannot write {p}: {ancestor} is not a directory", p)
    probe = ancestor / f".safecbf-probe-{os.getpid()}-{secrets.token_hex(4)}"
    try:
        os.close(os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
        os.unlink(probe)
    except OSError as exc:
        raise ResultFileError(f"cannot write {p}: {exc.strerror or exc} in {ancestor}",
                              p) from None
    return p


class _Progress:
    """Progress on stderr, by time: first after :attr:`FIRST` s, then every :attr:`EVERY` s.

    In a terminal the line is rewritten in place; otherwise (``progress=True`` with stderr
    redirected) each report is a line of its own.
    """

    FIRST, EVERY = 1.0, 2.0

    def __init__(self, total: int, label: str, enabled: bool | None):
        tty = sys.stderr.isatty()
        if enabled is None:
            enabled = tty and not os.environ.get("CI") and "PYTEST_CURRENT_TEST" not in os.environ
        self.enabled, self.total, self.label, self.tty = bool(enabled) and total > 0, total, \
            label, tty
        self.shown = False
        self.start = time.perf_counter()
        self.next = self.start + self.FIRST

    def update(self, k: int) -> None:
        """Report ``k`` completed steps if the time has come (cheap otherwise)."""
        if not self.enabled:
            return
        now = time.perf_counter()
        if now < self.next:
            return
        self.next = now + self.EVERY
        elapsed = now - self.start
        left = elapsed * (self.total - k) / k if k else float("nan")
        self._print(f"{self.label}: step {k} of {self.total} ({100 * k / self.total:.0f}%), "
                    f"{elapsed:.0f} s, about {left:.0f} s left")

    def _print(self, msg: str, final: bool = False) -> None:
        if self.tty:
            print(f"\r{msg:<78}", end="\n" if final else "", file=sys.stderr, flush=True)
        else:
            print(msg, file=sys.stderr, flush=True)
        self.shown = not final

    def close(self, completed: bool = True) -> None:
        """End the progress line: "done" after a complete run, just a newline otherwise."""
        if not (self.enabled and self.shown):
            return
        if completed:
            self._print(f"{self.label}: done in {time.perf_counter() - self.start:.1f} s",
                        final=True)
        elif self.tty:
            print(file=sys.stderr, flush=True)
        self.shown = False


def recording_bytes(n_agents: int, n_steps: int, n_rows: int) -> int:
    """Memory a simulation of ``n_steps`` steps records (and briefly needs), in bytes.

    Per step: positions and velocities, ``w``, ``delta``, the interval, the per-agent QP
    times, ``u`` (``8 (7 + 2 R) N`` bytes with ``R`` rows), the rows themselves, the status,
    and the time grid, leader and step-time columns with their temporaries.

    Parameters
    ----------
    n_agents, n_steps, n_rows : int
        N, the number of steps and the controller's number of rows.

    Returns
    -------
    int
    """
    per_step = 8 * (n_agents * (8 + 2 * n_rows) + 12) + n_agents
    return (n_steps + 1) * per_step


def simulate(
    scenario: Scenario, controller: str, solver: str = "exact", on_infeasible: str = "midpoint",
    steps: int | None = None, progress: bool | None = None,
    clarabel_tolerances: dict | None = None,
) -> SimulationResult:
    """Simulate the sampled-data closed loop on ``[0, T]``.

    Parameters
    ----------
    scenario : Scenario
        What to simulate.
    controller : {"clf", "qp1", "qp2"}
        Which QP each agent solves (or a controller registered in ``qp.CONTROLLERS``).
    solver : {"exact", "clarabel"}
        Closed-form solver (fast) or cvxpy + Clarabel (reference).
    on_infeasible : {"midpoint", "brake", "raise"}
        Policy where a QP has no solution (:class:`~safecbf.control.StepController`).
    steps : int, optional
        Simulate only the first ``steps`` sampling periods (default: all of ``[0, T]``).
    progress : bool, optional
        Print progress on stderr (first after a second, then every two seconds); default:
        on in a terminal, off under CI and pytest.
    clarabel_tolerances : dict, optional
        Clarabel settings for ``solver="clarabel"``.

    Returns
    -------
    SimulationResult

    Raises
    ------
    ScenarioError
        If an argument is invalid, or the run would record more than fits in memory (the
        message gives the estimate, the memory available and the number of steps that fit).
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
    setup_start = time.perf_counter()
    ctrl = StepController(scenario, controller, solver, on_infeasible, clarabel_tolerances)
    setup_time = time.perf_counter() - setup_start  # compilation, not counted in step_time
    sc = scenario
    n_total = sc.n_steps
    if steps is not None:
        if not (isinstance(steps, int | np.integer) and not isinstance(steps, bool | np.bool_)
                and 0 <= steps <= n_total):
            raise ScenarioError(f"steps = {steps!r}, expected an integer in [0, {n_total}] "
                                f"(T / dt = {n_total} sampling periods)", parameter="steps")
        n_total = int(steps)
    if controller == "qp1":
        _check_qp1_initial(scenario)
    n = sc.n_agents
    n_rows = len(row_names(controller))
    per_step = recording_bytes(n, 1, n_rows) // 2
    check_memory(
        recording_bytes(n, n_total, n_rows),
        f"simulating {sc.name} with T = {sc.T:g} s at dt = {sc.dt:g} s, {n_total:,} steps "
        f"for N = {n} agents,",
        "simulate fewer steps (steps= in Python, --steps on the command line; at most "
        "about {fit} fit), a shorter T or a larger dt",
        "T", unit_bytes=per_step,
    )
    t_grid = np.arange(n_total + 1) * sc.dt  # the first n_total + 1 instants of time_grid
    lead_pos, lead_vel = sc.leader_state(t_grid)
    if sc.n_steps + 1 > LEADER_CHECK_POINTS:  # the scenario checked only a sample
        sc._check_leader_speed(t_grid, lead_vel)
    used_vel = lead_vel if sc.leader_velocity_known else np.zeros_like(t_grid)

    x1 = np.empty((n_total + 1, n))
    x2 = np.empty((n_total + 1, n))
    x1[0], x2[0] = sc.x1_0, sc.x2_0
    w = np.empty((n_total, n))
    delta = np.empty((n_total, n))
    lower = np.empty((n_total, n))
    upper = np.empty((n_total, n))
    status = np.zeros((n_total, n), dtype=np.int8)
    rows_a = np.zeros((n_total, n_rows, n))
    rows_b = np.zeros((n_total, n_rows, n))
    step_time = np.zeros(n_total)
    qp_time = np.zeros((n_total, n))

    # Plant: acceleration = gain * w + drift, constant over each period.
    if sc.true_mass is None:
        gain, drift = np.ones(n), sc.f_hat
    else:
        gain, drift = 1.0 / (sc.g * sc.true_mass), np.zeros(n)
    dt = sc.dt
    half_dt2 = 0.5 * dt * dt
    bar = _Progress(n_total, f"{sc.name} {controller}", progress)

    def result(k_done: int, wall: float, stopped_by: BaseException | None = None):
        m = k_done
        metadata = {"scenario": sc.to_dict(), "provenance": dict(sc.provenance),
                    "versions": versions(), "wall_time_s": wall, "setup_time_s": setup_time,
                    "steps_completed": m, "steps_requested": n_total,
                    "complete": stopped_by is None}
        if stopped_by is not None:
            text = str(stopped_by)
            metadata["stopped_by"] = (type(stopped_by).__name__ + (f": {text}" if text else "")
                                      )[:500]
        return SimulationResult(
            t=t_grid[: m + 1].copy(), x1=x1[: m + 1], x2=x2[: m + 1],
            leader=np.array(lead_pos[: m + 1]), leader_velocity=np.array(lead_vel[: m + 1]),
            w=w[:m], u=w[:m] / sc.g, delta=delta[:m], status=status[:m],
            rows_a=rows_a[:m], rows_b=rows_b[:m],
            lower=lower[:m], upper=upper[:m], step_time=step_time[:m], qp_time=qp_time[:m],
            p=np.array(sc.p), v=np.array(sc.v), q=np.array(sc.q), gamma=np.array(sc.gamma),
            controller=controller, solver=solver, on_infeasible=on_infeasible,
            row_names=row_names(controller), metadata=metadata,
        )

    start = time.perf_counter()
    perf = time.perf_counter
    solve = ctrl.solve
    xa, xb = x1[0], x2[0]
    done = 0
    try:
        for k in range(n_total):
            t0 = perf()
            sol = solve(t_grid[k], xa, xb, lead_pos[k], used_vel[k])
            step_time[k] = perf() - t0
            wk = sol.w
            w[k], delta[k], status[k] = wk, sol.delta, sol.status
            lower[k], upper[k], qp_time[k] = sol.lower, sol.upper, sol.qp_time
            rows_a[k], rows_b[k] = sol.qp.a, sol.qp.b
            acc = gain * wk + drift
            xa = x1[k + 1] = xa + xb * dt + acc * half_dt2
            xb = x2[k + 1] = xb + acc * dt
            done = k + 1
            bar.update(done)
    except BaseException as exc:  # anything, Ctrl-C included: keep the run so far
        bar.close(completed=False)
        try:
            partial = result(done, perf() - start, stopped_by=exc)
        except Exception:  # e.g. no memory left even for the summary copies
            partial = None
        with contextlib.suppress(AttributeError, TypeError):
            exc.partial_result = partial
        raise
    bar.close()
    return result(n_total, perf() - start)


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


def simulate_desired_dynamics(scenario: Scenario, eps: float | None = None,
                              dt: float | None = None) -> dict:
    r"""Integrate the first-order desired dynamics :math:`\dot x_{i1} = x^d_{i2}` (Theorem 1).

    Forward Euler with step ``dt`` (default: the scenario's); the followers know the leader
    only through :math:`\xi_i`.

    Parameters
    ----------
    scenario : Scenario
        Graph, gains, leader, initial positions.
    eps : float, optional
        Overrides ``scenario.eps``.
    dt : float, optional
        Integration step.

    Returns
    -------
    dict
        ``t`` (n + 1,), ``x1`` (n + 1, N), ``leader`` (n + 1,), ``error_norm`` (n + 1,)
        (the 2-norm of the tracking errors) and ``bound`` (Theorem 1's ultimate bound).

    Raises
    ------
    ScenarioError
        If ``eps`` is below :data:`~safecbf.scenario.EPS_MIN` or not a number, ``dt`` is not
        in ``(0, T]``, or the run would not fit in memory.
    """
    if not isinstance(scenario, Scenario):
        raise ScenarioError(f"scenario is {type(scenario).__name__}, expected a Scenario",
                            parameter="scenario")
    eps = scenario.eps if eps is None else check_eps(eps)
    dt = scenario.dt if dt is None else _positive_scalar("dt", dt)
    if dt > scenario.T:
        raise ScenarioError(f"dt = {dt:g} is larger than T = {scenario.T:g}, expected "
                            "0 < dt <= T", parameter="dt")
    n_steps = int(np.floor(scenario.T / dt + 1e-9))
    check_memory(8 * (n_steps + 1) * (scenario.n_agents + 6),
                 f"integrating the desired dynamics over T = {scenario.T:g} s at dt = {dt:g} s "
                 f"({n_steps:,} steps, N = {scenario.n_agents})",
                 "use a larger dt (at most about {fit} steps fit) or a shorter T", "dt",
                 unit_bytes=8 * (scenario.n_agents + 6))
    t = np.arange(n_steps + 1) * dt
    lead, _ = scenario.leader_state(t)
    x = np.empty((n_steps + 1, scenario.n_agents))
    x[0] = scenario.x1_0
    zero = np.zeros(scenario.n_agents)
    dense_L = scenario.laplacian.toarray()
    for k in range(n_steps):
        xi, _ = C.consensus_errors(dense_L, scenario.leader_weights, x[k], zero, lead[k], 0.0)
        x_d2, _ = C.desired_velocity(xi, zero, scenario.k1, scenario.k2, eps)
        x[k + 1] = x[k] + dt * x_d2
    err = np.linalg.norm(x - lead[:, None], axis=1)
    return {"t": t, "x1": x, "leader": lead, "error_norm": err,
            "bound": C.theorem1_bound(scenario, eps)}
