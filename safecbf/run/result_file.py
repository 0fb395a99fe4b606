r"""A result on disk: one self-describing, checksummed ``.npz``, written atomically, read back."""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import os
import platform
import secrets
import sys
import warnings
import zipfile
import zlib
from pathlib import Path

import numpy as np

from ..errors import DestinationError, ResultFileError
from ..files import check_destination, fsync_directory

__all__ = ["FORMAT", "FORMAT_VERSION", "arrays_checksum", "check_writable", "is_result_file",
           "load", "result_path", "save", "versions"]

def versions() -> dict:
    """Versions of Python, the platform and the packages a run depends on.

    Returns
    -------
    dict
        Name -> version string (read once per process).
    """
    return dict(_versions())


@functools.cache
def _versions() -> dict:
    import importlib.metadata as md

    out = {"python": sys.version.split()[0], "platform": platform.platform()}
    for pkg in ("safecbf", "numpy", "numba", "scipy", "cvxpy", "clarabel", "matplotlib"):
        # an imported package says its version itself; the installed metadata is looked up
        # only for the others (each lookup scans the installation: ~2-20 ms in a new process)
        imported = getattr(sys.modules.get(pkg), "__version__", None)
        if isinstance(imported, str):
            out[pkg] = imported
            continue
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


#: Every array a result can hold (:class:`~safecbf.run.result.SimulationResult`'s fields).
ARRAYS = ("t", "x1", "x2", "leader", "leader_velocity", "w", "u", "delta", "status",
          "rows_a", "rows_b", "lower", "upper", "step_time", "qp_time", "p", "v", "q", "gamma")
#: What a result records (``record=``): the states and inputs, every array, or the metrics.
RECORDS = ("states", "full", "summary")
#: The ``format`` a result file's header declares, and the newest version this code reads.
FORMAT = "safecbf.SimulationResult"
FORMAT_VERSION = 2
#: The archive member that holds the header (JSON).
HEADER = "safecbf.json"
HEADER_KEYS = ("checksum", "arrays", "controller", "solver", "on_infeasible", "row_names",
               "metadata")
#: zlib level of the archive members: 1 is several times faster than 6 on these arrays and
#: compresses them almost as well.
COMPRESS_LEVEL = 1
_CORRUPT = (zipfile.BadZipFile, zlib.error, EOFError, ValueError, UnicodeDecodeError,
            OSError, KeyError)


def _stored_arrays(cls, record: str, solver: str) -> tuple:
    """Names of the result arrays a file of this record mode must hold."""
    bounds = ("p", "v", "q", "gamma")
    if record == "summary":
        return bounds
    states = ("t", "x1", "x2", "leader", "leader_velocity", "w", "delta", "status",
              "step_time")
    if record == "states":
        return states + bounds + (("qp_time",) if solver == "clarabel" else ())
    return ARRAYS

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
    if not p.name.strip() or p.name in (".", ".."):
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
    legacy = {f"{k}.npy" for k in ARRAYS}
    return legacy <= names and Path(path).with_suffix(".json").is_file()


def check_writable(path, overwrite: bool = False, option: str = "path",
                   force_option: str = "overwrite=True", need_bytes: int = 0) -> Path:
    """Check, before a run, that :meth:`SimulationResult.save` can write ``path``.

    The rule of every file safecbf writes (:func:`safecbf.files.check_destination`): a
    file that is not a safecbf result is never replaced unless ``overwrite``; a directory,
    a path under a file or a folder that cannot be written is refused. Creates nothing.

    Parameters
    ----------
    path : str or Path
        Where the result will be saved (as for :meth:`SimulationResult.save`).
    overwrite : bool
        Whether an existing file that is not a safecbf result may be replaced.
    option, force_option : str
        How the caller names the destination and the permission to replace, for the
        message (``"--out"`` and ``"--force"`` on the command line).
    need_bytes : int
        The result's estimated size: refused if its filesystem has less free space.

    Returns
    -------
    Path
        The ``.npz`` file that will be written.

    Raises
    ------
    ResultFileError
        If the name is refused, names a directory or a file that is not a safecbf result
        (unless ``overwrite``), lies under a file, or its folder cannot be written.
    """
    if not isinstance(overwrite, bool):
        raise ResultFileError(f"overwrite = {overwrite!r}, expected True or False", path)
    p = result_path(path)
    try:
        return check_destination(p, is_result_file, "result", force=overwrite,
                                 option=option, force_option=force_option,
                                 need_bytes=need_bytes)
    except DestinationError as exc:  # a result file's error, as every other of save's
        raise ResultFileError(str(exc), p) from None


def save(result, path, overwrite: bool = False) -> Path:
    """Write ``result`` to ``path`` (see :meth:`safecbf.run.result.SimulationResult.save`)."""
    arrays = _file_arrays(result)
    path = check_writable(path, overwrite, need_bytes=sum(a.nbytes for a in arrays.values()))
    header = _header(result, arrays, path)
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
    fsync_directory(path.parent)
    return path

def _file_arrays(result) -> dict:
    """Return the arrays a file holds: those stored (never recomputed ones), metrics."""
    arrays = {}
    derived = result.__dict__.get("_derived_names", set())
    for k in result._ARRAYS:
        value = None if k in derived else result.stored(k)
        if value is None and result.record == "full" and k in result._TRAJECTORY:
            value = getattr(result, k)  # every array of a full record is kept
        if value is not None and not (k == "qp_time" and result.solver != "clarabel"
                                      and result.record != "full"):
            arrays[k] = np.ascontiguousarray(value)
    if result.accumulators is not None:
        for k, value in result.accumulators.items():
            arrays[f"metrics_{k}"] = np.ascontiguousarray(value)
    return arrays

def _header(result, arrays: dict, path: Path) -> str:
    header = {
        "format": FORMAT, "format_version": FORMAT_VERSION,
        "record": result.record, "record_every": int(result.record_every),
        "checksum": arrays_checksum(arrays),
        "arrays": {k: {"dtype": a.dtype.str, "shape": list(a.shape)}
                   for k, a in arrays.items()},
        "controller": result.controller, "solver": result.solver,
        "on_infeasible": result.on_infeasible, "row_names": list(result.row_names),
        "metadata": result.metadata, "summary": result.summary(),
    }
    try:
        return json.dumps(header, indent=1, default=_json_default)
    except (TypeError, ValueError) as exc:
        raise ResultFileError(
            f"cannot save {path}: the result's metadata holds data JSON cannot store "
            f"({exc}); keep only str, numbers, bools, None, lists and dicts in metadata "
            "(nothing was written)", path) from None

def load(cls, path):
    """Read a result of class ``cls`` (see :meth:`safecbf.run.result.SimulationResult.load`)."""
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
            return _load_legacy(cls, path, zf, names)
        try:
            header = json.loads(zf.read(HEADER).decode("utf-8"))
        except _CORRUPT as exc:
            raise ResultFileError(f"{path} is corrupted: its {HEADER} cannot be read "
                                  f"({exc})", path) from None
        _check_header(path, header)
        record = header.get("record", "full")
        required = _stored_arrays(cls, record, header["solver"])
        listed = [k for k in header["arrays"] if isinstance(k, str)]
        arrays = {}
        for name in dict.fromkeys([*required, *listed]):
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
    acc = {k[len("metrics_"):]: arrays.pop(k) for k in list(arrays)
           if k.startswith("metrics_")}
    fields = {k: v for k, v in arrays.items() if k in cls._ARRAYS}
    return cls(**fields, controller=header["controller"], solver=header["solver"],
               on_infeasible=header["on_infeasible"],
               row_names=tuple(header["row_names"]), metadata=header["metadata"],
               record=record, record_every=int(header.get("record_every", 1)),
               accumulators=acc or None)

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
    from ..control.policies import POLICIES
    from ..control.step import SOLVERS
    from ..model.scenario import _show

    def whole(x):
        return isinstance(x, int) and not isinstance(x, bool) and x >= 1

    def entry(x):
        return (isinstance(x, dict) and isinstance(x.get("dtype"), str)
                and isinstance(x.get("shape"), list)
                and all(isinstance(k, int) and not isinstance(k, bool) and k >= 0
                        for k in x["shape"]))

    rules = [  # field, whether the value is acceptable, what is expected
        ("record", lambda x: x in RECORDS, f"one of {list(RECORDS)}"),
        ("record_every", whole, "a whole number >= 1"),
        ("checksum", lambda x: isinstance(x, str) and x.startswith("sha256:"),
         "'sha256:' and a hex digest"),
        ("controller", lambda x: isinstance(x, str) and x != "", "a controller's name"),
        ("solver", lambda x: x in SOLVERS, f"one of {list(SOLVERS)}"),
        ("on_infeasible", lambda x: x in POLICIES, f"one of {list(POLICIES)}"),
        ("row_names", lambda x: isinstance(x, list) and all(isinstance(r, str) for r in x),
         "a list of str"),
        ("metadata", lambda x: isinstance(x, dict), "a mapping (JSON object)"),
    ]
    for key, ok, expected in rules:
        if key in header and not ok(header[key]):
            raise ResultFileError(f"{path}: {key} = {_show(header[key])} in {HEADER}, "
                                  f"expected {expected} (the header was edited or damaged)",
                                  path)
    for name, value in header["arrays"].items():
        if not entry(value):
            raise ResultFileError(f"{path}: arrays[{name!r}] = {_show(value)} in {HEADER}, "
                                  "expected {'dtype': str, 'shape': [whole numbers >= 0]} "
                                  "(the header was edited or damaged)", path)

def _load_legacy(cls, path: Path, zf: zipfile.ZipFile, names: set):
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
                  "no checksum); save it again to get one result-checking file",
                  stacklevel=3)
    fields["row_names"] = tuple(fields["row_names"])
    return cls(**arrays, **fields)


