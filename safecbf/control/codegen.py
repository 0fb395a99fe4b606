r"""Compiled modules generated from templates: the one short step between readable code and Numba.

The compiled step (:mod:`safecbf.control.compiled`) and the compiled run
(:mod:`safecbf.run.compiled`) are written as Python templates calling the functions of
:mod:`safecbf.model.constraints` and a controller's rows. A line of a template that names a
*snippet* (``AGENT_QP``, ``AGENT_QPS(lo, hi)``, ...) is replaced by that snippet's code at its
indentation (:func:`expand`): Numba would otherwise count the references of every array
passed to a function it does not inline, per agent and call (measured on fig3: the run took
4x longer with the agent's QP as an ``inline="always"`` function). That is all the
generation does; ``python -m safecbf kernel --show CONTROLLER`` prints the module that runs.

**Compiled once per machine.** A generated module is written into a cache directory
(:func:`cache_dir`: ``$SAFECBF_CACHE_DIR``, else ``$XDG_CACHE_HOME/safecbf`` or
``~/.cache/safecbf``) and its functions are compiled with :func:`njit`, Numba's with a disk
cache of its own (:class:`DiskCache`). Numba's cache only notices edits to the file of the
function it caches, not to the functions it calls in other modules (numba/numba#1833), so the
module's *name* carries a hash of the source of every function it compiles
(:func:`source_key`): an edited family or controller gets a new module and is compiled
afresh; an unchanged one is loaded from disk in a new process.

**A cache that heals.** Numba reads its entries (an index ``.nbi`` and compiled code
``.nbc`` per function, in ``__pycache__``) with :mod:`pickle` and trusts them: a truncated
or bit-flipped entry used to fail every later run (``UnpicklingError``, ``EOFError``), and a
flipped bit in the machine code would not even be noticed. :class:`DiskCache` seals each
entry it writes with a SHA-256 of its contents and reads only what it sealed: an entry that
is unreadable, truncated, damaged or not its own is discarded and compiled again, with one
line on stderr (once per entry and process). A cache that cannot be written (read-only, a
full disk) is not an error either: the module is compiled in memory, with one line saying
so, and nothing is left on disk. The generated module itself is compiled from its text,
never from a ``.pyc``.
"""

from __future__ import annotations

import builtins
import contextlib
import hashlib
import inspect
import linecache
import os
import pickle
import re
import sys
import types as pytypes
import uuid
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import NamedTuple

import numba
import numpy as np
from numba.core import caching

from ..errors import ScenarioError
from ..files import remove_leftovers
from ..model import constraints as C

__all__ = ["CACHE_ENV", "DiskCache", "block", "cache_dir", "cannot_compile", "check_entries",
           "expand", "generated_module", "module_name", "njit", "notice", "source_key"]

#: Environment variable that overrides :func:`cache_dir`.
CACHE_ENV = "SAFECBF_CACHE_DIR"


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


# --------------------------------------------------------------------------- snippets
def expand(text: str, snippets: Mapping[str, str | Callable[[str], str]]) -> str:
    """Replace each line of ``text`` that names a snippet by the snippet's code, recursively.

    A line ``NAME`` is replaced by ``snippets["NAME"]`` (a string); a line ``NAME(args)`` by
    ``snippets["NAME("](args)`` (a function of the text between the parentheses; such a
    line may continue over several lines). The replacement is indented as the line it
    replaces, and is expanded in turn.

    Parameters
    ----------
    text : str
        Template text.
    snippets : mapping
        ``"NAME"`` -> code, and ``"NAME("`` -> function of the argument text returning code.

    Returns
    -------
    str
    """
    calls = tuple(name for name in snippets if name.endswith("("))
    out = []
    lines = iter(text.splitlines(keepends=True))
    for line in lines:
        stripped = line.strip()
        call = next((name for name in calls if stripped.startswith(name)), None)
        while call and line.count("(") > line.count(")"):  # a call over several lines
            line = line.rstrip() + " " + next(lines).strip() + "\n"
            stripped = line.strip()
        if call and stripped.endswith(")"):
            code = snippets[call](stripped[len(call):-1])
        elif stripped in snippets and not stripped.endswith("("):
            code = snippets[stripped]
        else:
            out.append(line)
            continue
        indent = line[: len(line) - len(line.lstrip())]
        out.extend(indent + part if part.strip() else part
                   for part in expand(code, snippets).splitlines(keepends=True))
    return "".join(out)


def block(code: str, name: str) -> Callable[[str], str]:
    """Return the snippet function of a block over agents ``lo`` to ``hi - 1``: ``NAME(lo, hi)``.

    Parameters
    ----------
    code : str
        The block's code, with ``LO`` and ``HI`` where the bounds go.
    name : str
        The snippet's name (for the error message).

    Returns
    -------
    callable
    """
    def replace(args_text: str) -> str:
        args = [part.strip() for part in args_text.split(",")]
        if len(args) != 2 or not all(args):
            raise ValueError(f"kernel template: {name}({args_text}), expected {name}(lo, hi)")
        return re.sub(r"\bHI\b", args[1], re.sub(r"\bLO\b", args[0], code))
    return replace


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
            with warnings.catch_warnings():  # a probe: numpy warns on np.object, np.str
                warnings.simplefilter("ignore", FutureWarning)
                found = hasattr(value, attr)
                item = getattr(value, attr) if found else None
            if found:
                _reach(item, f"{value.__name__}.{attr}", (), seen, out)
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


def source_key(roots, texts=()) -> str:
    """Hash of the source of every function a generated module compiles.

    The texts given (the template, the generated module, the generating modules' source),
    the whole of :mod:`safecbf.model.constraints` (its compiled primitives, such as
    ``positive_part``'s Numba implementation, are registered there and reached by no
    function's globals), and, recursively from ``roots`` (the controller's rows function and
    the shared functions the template calls), every function, class and constant reached
    through their globals (a function without source counts by its bytecode; a global
    array, which Numba compiles in as a constant, by its dtype, shape and bytes), together
    with the versions of Python, numpy and Numba.

    Parameters
    ----------
    roots : iterable of callable
        Functions whose source, recursively, the key covers.
    texts : iterable of str
        Texts the key covers as they are.

    Returns
    -------
    str
        24 hexadecimal digits.
    """
    out = [*texts, Path(__file__).read_text(), Path(C.__file__).read_text(), sys.version,
           np.__version__, numba.__version__]
    seen: set = set()
    for fn in roots:
        _collect(fn, seen, out)
    return hashlib.sha256("\n\0".join(out).encode()).hexdigest()[:24]


# --------------------------------------------------------------------------- the disk cache
_NOTICED: set[str] = set()


def notice(text: str) -> None:
    """Print ``safecbf: text`` on stderr, once per process for one text.

    Parameters
    ----------
    text : str
        One line.
    """
    if text not in _NOTICED:
        _NOTICED.add(text)
        print(f"safecbf: {text}", file=sys.stderr, flush=True)


def _reason(exc: BaseException) -> str:
    said = getattr(exc, "strerror", None) or str(exc).strip()
    return said.splitlines()[0] if said else type(exc).__name__


def _cannot_write(directory, exc: BaseException) -> None:
    notice(f"cannot write the kernel cache in {directory} ({_reason(exc)}); compiling in "
           f"memory, for this process only (set {CACHE_ENV} to a writable directory to keep "
           "compiled code between processes)")


#: The start of every cache entry :class:`DiskCache` writes; a SHA-256 of the rest follows.
SEAL = b"safecbf kernel cache entry 1\n"


class DamagedEntry(Exception):
    """A cache entry that is not whole, or not one :class:`DiskCache` wrote."""


def _sealed(payload: bytes) -> bytes:
    return SEAL + hashlib.sha256(payload).digest() + payload


def _unsealed(raw: bytes) -> bytes:
    head = len(SEAL) + 32
    if not raw.startswith(SEAL):
        raise DamagedEntry("truncated" if SEAL.startswith(raw) else "not written by safecbf")
    if len(raw) < head or hashlib.sha256(raw[head:]).digest() != raw[len(SEAL):head]:
        raise DamagedEntry("truncated or damaged: its checksum does not match")
    return raw[head:]


class _Locator(caching.InTreeCacheLocator):
    """``__pycache__`` beside the generated module, also when it can only be read.

    Numba's own locators give up on a directory they cannot write and fall back to one
    elsewhere (``~/.cache/numba``); here a read-only cache still serves what it holds, and
    :meth:`DiskCache.save_overload` says that it cannot keep the rest.
    """

    @classmethod
    def from_function(cls, py_func, py_file):
        return cls(py_func, py_file) if os.path.isfile(py_file) else None


class _Impl(caching.CompileResultCacheImpl):
    _locator_classes = [_Locator]


class _SealedFile(caching.IndexDataCacheFile):
    """Numba's index and data files, each sealed with a SHA-256 of its contents."""

    def _read(self, path) -> bytes:
        return _unsealed(Path(path).read_bytes())

    def _write_sealed(self, path, payload: bytes) -> None:
        # under a temporary name carrying this process's number (Numba's carries none), so
        # that what a process killed while writing left is removed by the next one
        path = Path(path)
        remove_leftovers(path.parent, ".tmp-", ".nbx")
        tmp = path.with_name(f".tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}-{path.name}.nbx")
        try:
            with open(tmp, "wb") as f:
                f.write(_sealed(payload))
            os.replace(tmp, path)
        except BaseException:
            with contextlib.suppress(OSError):
                tmp.unlink()
            raise

    def _load_index(self):
        try:
            raw = self._read(self._index_path)
        except FileNotFoundError:
            return {}
        version, stamp, overloads = pickle.loads(raw)
        if version != self._version or stamp != self._source_stamp:
            return {}  # another Numba, or an edited file: stale, not damaged
        return overloads

    def _save_index(self, overloads):
        self._write_sealed(self._index_path,
                           self._dump((self._version, self._source_stamp, overloads)))

    def _load_data(self, name):
        return pickle.loads(self._read(self._data_path(name)))

    def _save_data(self, name, data):
        self._write_sealed(self._data_path(name), self._dump(data))

    def entries(self) -> list[Path]:
        """Return the index and the data files of this function (those that exist)."""
        base = Path(self._index_path)
        stem = base.name[: -len(".nbi")]
        return [p for p in (base, *base.parent.glob(f"{stem}.*.nbc")) if p.is_file()]

    def discard(self) -> None:
        """Remove the index and the data files (what cannot be removed stays unread)."""
        for path in self.entries():
            with contextlib.suppress(OSError):
                path.unlink()


class DiskCache(caching.FunctionCache):
    """Numba's per-function disk cache, sealed: what is not whole is discarded, not loaded.

    Every entry is written under a temporary name and renamed (Numba's own writing) and
    sealed with a SHA-256 of its contents (:data:`SEAL`). Loading an entry that is missing
    or stale is a miss, as in Numba; one that is unreadable, truncated, damaged or foreign
    (anything :func:`pickle.loads` or Numba's rebuilding of the compiled code raises) is
    discarded, with one line on stderr, and the function is compiled again and saved anew.
    A cache that cannot be written costs the saving only: one line says that the code is
    compiled in memory, and the run goes on.
    """

    _impl_class = _Impl

    def __init__(self, py_func):
        super().__init__(py_func)
        self._cache_file = _SealedFile(cache_path=self._cache_path,
                                       filename_base=self._impl.filename_base,
                                       source_stamp=self._impl.locator.get_source_stamp())

    def load_overload(self, sig, target_context):
        """Load the compiled code of ``sig``; None if missing, stale, or discarded as damaged.

        Parameters
        ----------
        sig : signature
            What to load.
        target_context : BaseContext
            Numba's target context.

        Returns
        -------
        CompileResult or None
        """
        try:
            return super().load_overload(sig, target_context)
        except Exception as exc:  # noqa: BLE001  (whatever reading a damaged entry raises)
            name = Path(self._cache_file._index_path).name[: -len(".nbi")]
            self._cache_file.discard()
            why = str(exc) if isinstance(exc, DamagedEntry) else \
                f"{type(exc).__name__}: {_reason(exc)}"
            notice(f"the kernel cache entry {name} in {self._cache_path} could not be read "
                   f"({why}); discarded, compiling it again")
            return None

    def save_overload(self, sig, data):
        """Save the compiled code of ``sig``; a cache that cannot be written is said, once.

        Parameters
        ----------
        sig : signature
            What was compiled.
        data : CompileResult
            Numba's result.
        """
        try:
            super().save_overload(sig, data)
        except OSError as exc:
            self.disable()
            _cannot_write(self._cache_path, exc)


def njit(**options):
    """:func:`numba.njit`, whose ``cache=True`` is the sealed :class:`DiskCache`.

    The generated modules compile every function with it (``njit`` in their namespace).

    Parameters
    ----------
    **options
        Numba's options; ``cache`` (default False) attaches a :class:`DiskCache`.

    Returns
    -------
    callable
        A decorator returning Numba's dispatcher.
    """
    cache = options.pop("cache", False)

    def decorate(fn):
        dispatcher = numba.njit(**options)(fn)
        if cache:
            try:
                dispatcher._cache = DiskCache(dispatcher.py_func)  # Numba's enable_caching
            except (OSError, RuntimeError) as exc:
                _cannot_write(cache_dir(), exc)
        return dispatcher
    return decorate


# --------------------------------------------------------------------------- loading
class Spec(NamedTuple):
    """What a generated module compiles: ``ROWS``, ``N_ROWS`` and ``CACHE`` in its namespace."""

    rows: object
    n_rows: int
    cache: bool


#: Generated modules being imported: module name -> what they compile (read by the module).
PENDING: dict[str, Spec] = {}


def _write(directory: Path, name: str, text: str) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"{name}.py"
    data = text.encode()
    try:
        if path.read_bytes() == data:
            return path
        damaged = True  # its name is the hash of its text: another text is a damaged file
    except FileNotFoundError:
        damaged = False
    except OSError:
        damaged = True
    remove_leftovers(directory, ".tmp-", ".py")  # of a process killed while writing
    tmp = directory / f".tmp-{os.getpid()}-{name}.py"
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    if damaged:
        notice(f"the kernel module {path} was damaged; written again")
    return path


def _import(name: str, text: str, path: Path | None, spec: Spec) -> pytypes.ModuleType:
    """Run ``text`` as module ``name`` (its file ``path``, or in memory only if None)."""
    if path is None:  # tracebacks and Numba's messages still quote the lines
        filename = f"<safecbf kernel {name}>"
        linecache.cache[filename] = (len(text), None, text.splitlines(keepends=True), filename)
    else:
        filename = str(path)
    PENDING[name] = spec
    try:
        module = pytypes.ModuleType(name)
        if path is not None:
            module.__file__ = filename
        sys.modules[name] = module
        try:  # from the text, never a .pyc that could itself be damaged
            exec(compile(text, filename, "exec"), module.__dict__)
        except BaseException:
            sys.modules.pop(name, None)
            raise
        return module
    finally:
        PENDING.pop(name, None)


def module_name(kind: str, controller: str, text: str, roots) -> str:
    """Return the generated module's name: ``safecbf_{kind}_{controller}_{source key}``.

    Parameters
    ----------
    kind : str
        ``"step"`` or ``"run"``.
    controller : str
        The controller's name.
    text : str
        The generated module's source.
    roots : iterable of callable
        What :func:`source_key` follows from.

    Returns
    -------
    str
    """
    safe = "".join(ch if ch.isalnum() else "_" for ch in controller)[:32]
    return f"safecbf_{kind}_{safe}_{source_key(roots, (text,))}"


def generated_module(kind: str, controller: str, text: str, roots, rows,
                     n_rows: int) -> pytypes.ModuleType:
    """Write ``text`` into the cache as ``safecbf_{kind}_{controller}_{key}`` and import it.

    The module runs from ``text`` (never a ``.pyc``); the file is what Numba's cache keys on
    and what a reader opens. A cache directory that cannot be written is said in one line
    and the module is then compiled in memory only, with nothing written anywhere.

    Parameters
    ----------
    kind : str
        ``"step"`` or ``"run"``.
    controller : str
        The controller's name (a key of :data:`~safecbf.control.rows.CONTROLLERS`).
    text : str
        The generated module's source.
    roots : iterable of callable
        What :func:`source_key` follows from (the rows function first).
    rows : callable
        The controller's rows function (``ROWS`` in the module).
    n_rows : int
        Its number of rows.

    Returns
    -------
    module

    Raises
    ------
    NumbaError
        If Numba cannot compile what the module compiles at import.
    """
    name = module_name(kind, controller, text, roots)
    if name in sys.modules:
        return sys.modules[name]
    directory = cache_dir()
    try:
        path = _write(directory, name, text)
    except OSError as exc:  # no cache: compiled in memory, nothing written anywhere
        _cannot_write(directory, exc)
        path = None
    return _import(name, text, path, Spec(rows, n_rows, path is not None))


def check_entries(names) -> int:
    """Discard the damaged cache entries of the generated modules ``names``, before they load.

    What :class:`DiskCache` would discard at the first call (an entry not sealed by it, or
    whose checksum does not match), found without compiling anything: a build checks its
    kernels' entries here, where a notice can be printed, before running notebooks whose
    kernels must not write to stderr.

    Parameters
    ----------
    names : iterable of str
        Generated module names (:func:`module_name`).

    Returns
    -------
    int
        How many entries were discarded.
    """
    folder = cache_dir() / "__pycache__"
    discarded = 0
    for name in names:
        for path in sorted((*folder.glob(f"{name}.*.nbi"), *folder.glob(f"{name}.*.nbc"))):
            try:
                _unsealed(path.read_bytes())
            except FileNotFoundError:  # replaced or removed meanwhile by another process
                continue
            except (OSError, DamagedEntry) as exc:
                with contextlib.suppress(OSError):
                    path.unlink()
                discarded += 1
                notice(f"the kernel cache entry {path.name} in {folder} could not be read "
                       f"({_reason(exc)}); discarded, it will be compiled again")
    return discarded


def cannot_compile(controller: str, rows, exc: Exception) -> ScenarioError:
    """Return the error of a controller whose rows Numba cannot compile.

    Parameters
    ----------
    controller : str
        Its name.
    rows : callable
        Its rows function.
    exc : Exception
        Numba's error.

    Returns
    -------
    ScenarioError
    """
    said = str(exc).strip().splitlines()
    return ScenarioError(
        f"controller {controller!r}: its rows function {rows.__name__!r} cannot be "
        "compiled for the exact solver; decorate it, and every function it calls, with "
        "safecbf.model.constraints.jittable and use only operations Numba supports, or use "
        f"solver='clarabel' (Numba: {' '.join(said[:2])})", parameter="controller")
