"""The house keeps its shape: layers that follow the pipeline, imports only downwards, no circle.

The package reads top-down as the paper becomes code: the model (the paper's objects), one
control step, many steps, judged studies, pages. A module may import from its own layer and
the layers below it, never from one above; and no group of modules imports itself round in a
circle, not even through an import inside a function. Every file states its one concern in
the first line of its docstring, and the README's layout lists every file.
"""

import ast
import re
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "safecbf"
README = PACKAGE.parent / "README.md"

#: Layers from the bottom up. ``errors`` and ``files`` are the floor every layer stands on;
#: the package's face (``__init__``), the command line and the benchmark stand on everything.
LAYERS = (
    ("safecbf.errors", "safecbf.files", "safecbf.version"),
    ("safecbf.model",),
    ("safecbf.control",),
    ("safecbf.run",),
    ("safecbf.study",),
    ("safecbf.pages",),
    ("safecbf", "safecbf.__main__", "safecbf.bench"),
)


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def layer(module: str) -> int:
    best = None
    for k, names in enumerate(LAYERS):
        for name in names:
            if module == name or (name != "safecbf" and module.startswith(name + ".")):
                if best is None or len(name) > len(best[1]):
                    best = (k, name)
    if best is None:
        raise AssertionError(f"{module} is in no layer of LAYERS: give it one")
    return best[0]


def resolve(module: str, node: ast.ImportFrom) -> list[str]:
    """The safecbf modules an import statement loads (a name that is a module counts too)."""
    if node.level:
        is_package = MODULES[module].name == "__init__.py"
        base = module.split(".")
        base = base if is_package else base[:-1]
        base = base[: len(base) - (node.level - 1)]
        target = ".".join(base + ([node.module] if node.module else []))
    else:
        target = node.module or ""
    if not target.startswith("safecbf"):
        return []
    out = []
    for alias in node.names:
        sub = f"{target}.{alias.name}"
        out.append(sub if sub in MODULES else target)
    return out


def imports_of(module: str, source: str | None = None) -> set[str]:
    tree = ast.parse(MODULES[module].read_text() if source is None else source)
    found = set()
    for node in ast.walk(tree):  # every import, at the top or inside a function
        if isinstance(node, ast.ImportFrom):
            found.update(resolve(module, node))
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.startswith("safecbf"))
    found.discard(module)
    # a submodule's import loads its packages' __init__ too, which import nothing: the
    # dependency that matters is on the module named
    return {m for m in found if m in MODULES}


GRAPH = {m: imports_of(m) for m in MODULES}


def test_every_module_is_in_a_layer_and_says_its_concern_in_one_line():
    for module, path in MODULES.items():
        layer(module)
        doc = ast.get_docstring(ast.parse(path.read_text()), clean=False)
        assert doc, f"{module}: no docstring saying what it is for"
        first = doc.strip().splitlines()[0]
        assert len(first) <= 100 and first.endswith((".", ":")), \
            f"{module}: the docstring's first line should state its concern in one sentence"


@pytest.mark.parametrize("module", sorted(MODULES))
def test_no_module_imports_from_a_layer_above_it(module):
    upward = sorted(m for m in GRAPH[module] if layer(m) > layer(module))
    assert not upward, (f"{module} (layer {layer(module)}) imports {upward} from above "
                        f"(layers {[layer(m) for m in upward]})")


def cycles(graph: dict) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_modules_import_each_other_in_a_circle():
    found = cycles({m: GRAPH[m] - {"safecbf"} for m in GRAPH})
    assert not found, f"import circles: {found}"


def test_the_circle_finder_finds_circles():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_the_layer_check_sees_an_upward_import():
    source = "def f():\n    from ..run.driver import simulate\n"
    assert "safecbf.run.driver" in imports_of("safecbf.control.step", source)
    assert layer("safecbf.run.driver") > layer("safecbf.control.step")
    source = "from safecbf.pages import plots\n"
    assert "safecbf.pages.plots" in imports_of("safecbf.model.constraints", source)


def test_the_generated_modules_import_only_from_their_own_layer_and_below():
    """The compiled step is control's, the compiled run is run's: their generated text too
    (the plane's step and run loop are one generated module, control's)."""
    from safecbf.control import compiled as step
    from safecbf.control import plane_step
    from safecbf.run import compiled as run

    for module, text in (("safecbf.control.compiled", step.module_text()),
                         ("safecbf.run.compiled", run.module_text()),
                         *(("safecbf.control.plane_step", plane_step.module_text(c))
                           for c in plane_step.PLANE_CONTROLLERS)):
        ast.parse(text)  # the module that runs is Python a reader can open
        upward = sorted(m for m in imports_of(module, text) if layer(m) > layer(module))
        assert not upward, f"{module}'s generated module imports {upward} from above"
        assert not re.search(r"^\s*[A-Z_]+(\(.*\))?\s*$", text, re.M), \
            f"{module}: a snippet line was left unexpanded"


def layout_files(block: str) -> set[str]:
    """The files a layout tree names: ``dir/`` lines open a folder, names may share a line."""
    files, folders, pending = set(), [], False
    for line in block.splitlines():
        if not line.strip():
            continue
        depth = (len(line) - len(line.lstrip())) // 2
        names = re.split(r"\s{2,}", line.strip())[0]
        if not pending:
            folders = folders[:depth]
        for name in (n.strip() for n in names.split(",")):
            if name.endswith("/"):  # a folder: its __init__.py says what it holds
                folders = folders[:depth] + [name.rstrip("/")]
                if depth:
                    files.add("/".join([*folders, "__init__.py"]))
            elif name:
                files.add("/".join([*folders, name]))
        pending = names.endswith(",")
    return files


def test_the_readme_layout_lists_every_file():
    layout = README.read_text().split("## Layout", 1)[1].split("\n## ", 1)[0]
    tree = layout.split("```\n", 1)[1].split("```", 1)[0]
    listed = layout_files(tree)
    actual = {str(p.relative_to(PACKAGE.parent)) for p in MODULES.values()}
    assert listed == actual, (f"README's layout lacks {sorted(actual - listed)} and lists "
                              f"{sorted(listed - actual)}, which do not exist")


def test_every_module_path_a_reader_is_shown_exists():
    """A path like safecbf/claims.py in the README, the report's templates, the mathematics
    or a notebook names a module that exists (the layering moved every module once)."""
    root = PACKAGE.parent
    places = [README, root / "reports" / "mathematics.md",
              *sorted((root / "reports" / "templates").glob("*")),
              *sorted((root / "notebooks").glob("*.ipynb"))]
    missing = sorted({(place.name, path) for place in places
                      for path in re.findall(r"safecbf/[\w/]+\.py", place.read_text())
                      if not (root / path).is_file()})
    assert not missing, missing


@pytest.mark.slow
def test_kernel_show_prints_the_module_that_runs(capsys):
    """``python -m safecbf kernel --show`` prints the very text the cache compiles, per part."""
    from pathlib import Path as _Path

    from safecbf.__main__ import main
    from safecbf.control.compiled import step_kernel
    from safecbf.run.compiled import run_kernels

    loaded = {"step": _Path(step_kernel("qp2").py_func.__code__.co_filename),
              "run": _Path(run_kernels("qp2").__file__)}
    for part in ("step", "run"):
        assert main(["kernel", "--show", "qp2", "--part", part]) == 0
        out = capsys.readouterr().out
        header, text = out.split("\n", 2)[:2], out.split("\n", 2)[2]
        assert str(loaded[part]) in header[1], (part, header)
        assert text == loaded[part].read_text() + "\n", f"--show {part} is not what runs"
    assert main(["kernel", "--show", "nope"]) == 2
    assert "controller = 'nope', expected one of" in capsys.readouterr().err
