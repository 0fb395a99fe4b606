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
``~/.cache/safecbf``) and compiled there with Numba's ``cache=True``. Numba's own cache only
notices edits to the file of the function it caches, not to the functions it calls in other
modules (numba/numba#1833), so the module's *name* carries a hash of the source of every
function it compiles (:func:`source_key`): an edited family or controller gets a new module
and is compiled afresh; an unchanged one is loaded from disk in a new process. A cache
directory that cannot be written is not an error: the module is then compiled in memory only.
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
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import NamedTuple

import numba
import numpy as np
from numba.core.errors import NumbaError

from ..errors import ScenarioError
from ..model import constraints as C

__all__ = ["CACHE_ENV", "block", "cache_dir", "cannot_compile", "expand", "generated_module",
           "module_name", "source_key"]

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
    if path.is_file() and path.read_text() == text:
        return path
    tmp = directory / f".{name}.{os.getpid()}.tmp"
    tmp.write_text(text)
    os.replace(tmp, path)
    return path


def _import(path: Path, name: str, spec: Spec) -> pytypes.ModuleType:
    PENDING[name] = spec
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
    try:
        path = _write(cache_dir(), name, text)
        return _import(path, name, Spec(rows, n_rows, True))
    except NumbaError:
        raise
    except (OSError, RuntimeError) as exc:  # cache not writable: compile in memory only
        warnings.warn(f"safecbf: cannot use the kernel cache in {cache_dir()} ({exc}); "
                      f"compiling without a disk cache (set {CACHE_ENV} to a writable "
                      "directory to keep compiled code between processes)", stacklevel=4)
        path = _write(Path(tempfile.mkdtemp(prefix="safecbf-kernel-")), name, text)
        return _import(path, name, Spec(rows, n_rows, False))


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
