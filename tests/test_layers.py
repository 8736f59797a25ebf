"""The package's imports point downward through the layers (DESIGN.md "Layers") and no two
files import each other, directly or through others. Every import counts: module level,
inside functions, under `if TYPE_CHECKING`.

Layers, low to high; a file may import its own layer or lower ones:
  0  sphere, and the shared utilities (errors, files, colour, config, report, memory)
  1  wavelets, brdf, lighting, geometry
  2  visibility
  3  render, intrinsic
  4  inverse
  5  export, footage
  6  bench, demo, cli — and every package's own command line (`cli.py`, `*_cli.py`)

The benchmarks live in the package (`relight bench`), but only they import `relight.bench`:
the product (demo, reports, commands) does not (`relight.cli` dispatches to them by name).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "relight"

LAYERS = {
    "sphere": 0, "errors": 0, "files": 0, "colour": 0, "config": 0, "report": 0, "memory": 0, "__init__": 0,
    "wavelets": 1, "brdf": 1, "lighting": 1, "geometry": 1,
    "visibility": 2,
    "render": 3, "intrinsic": 3,
    "inverse": 4,
    "export": 5, "footage": 5,
    "bench": 6, "demo": 6, "cli": 6,
}
CLI = 6

# Edges that break the rules today, in files whose owners are reshaping them; each is
# (importing file, imported file). Empty this list as they are fixed; a new violation fails,
# and so does an entry that no longer occurs.
ALLOWED: set[tuple[str, str]] = set()
# Cycles known today, each as the sorted files of one strongly connected component.
ALLOWED_CYCLES: set[tuple[str, ...]] = set()


def _name(path: Path) -> str:
    return path.relative_to(ROOT).as_posix()


def _module_file(dotted: str) -> Path | None:
    """The file of module `relight.a.b` (a package's `__init__.py`), or None if it is none."""
    base = ROOT.joinpath(*dotted.split("."))
    if base.with_suffix(".py").is_file():
        return base.with_suffix(".py")
    if (base / "__init__.py").is_file():
        return base / "__init__.py"
    return None


def _package_of(path: Path) -> str:
    """Dotted package a relative import in `path` starts from."""
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1])


def imports(path: Path, source: str | None = None) -> set[Path]:
    """Files of the package that `path` (or `source` standing in for it) imports; each
    `from m import x` counts as importing the submodule `m.x` when that is a file, else `m`."""
    found: set[Path] = set()
    tree = ast.parse(path.read_text() if source is None else source, str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
            found |= {f for t in targets if t.startswith("relight") for f in [_module_file(t)] if f}
        elif isinstance(node, ast.ImportFrom):
            module = node.module or ""
            if node.level:
                base = _package_of(path).split(".")
                base = base[: len(base) - (node.level - 1)]
                module = ".".join(base + ([module] if module else []))
            if not (module == "relight" or module.startswith("relight.")):
                continue
            for alias in node.names:
                sub = _module_file(f"{module}.{alias.name}")
                target = sub or _module_file(module)
                if target is not None:
                    found.add(target)
    found.discard(path)
    return found


def layer(path: Path) -> int:
    rel = path.relative_to(PACKAGE).with_suffix("")
    if rel.name == "cli" or rel.name.endswith("_cli"):
        return CLI
    return LAYERS[rel.parts[0]]


def graph() -> dict[Path, set[Path]]:
    return {path: imports(path) for path in sorted(PACKAGE.rglob("*.py"))}


def upward_edges(edges: dict[Path, set[Path]]) -> set[tuple[str, str]]:
    return {(_name(a), _name(b)) for a, targets in edges.items() for b in targets if layer(b) > layer(a)}


def cycles(edges: dict[Path, set[Path]]) -> list[tuple[str, ...]]:
    """Strongly connected components with more than one file (Tarjan, iterative)."""
    index: dict[Path, int] = {}
    low: dict[Path, int] = {}
    stack: list[Path] = []
    on_stack: set[Path] = set()
    found = []
    counter = 0
    for root in edges:
        if root in index:
            continue
        work = [(root, iter(sorted(edges[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in edges:
                    continue
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(edges[child]))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    found.append(tuple(sorted(_name(m) for m in component)))
    return found


def test_every_file_has_a_layer():
    unknown = [_name(p) for p in PACKAGE.rglob("*.py") if p.relative_to(PACKAGE).with_suffix("").parts[0] not in LAYERS]
    assert not unknown, f"add these to LAYERS (and DESIGN.md): {unknown}"


def test_imports_point_downward():
    upward = upward_edges(graph())
    new = sorted(upward - ALLOWED)
    assert not new, "imports from a lower layer to a higher one:\n" + "\n".join(f"  {a} -> {b}" for a, b in new)
    fixed = sorted(ALLOWED - upward - bench_edges(graph()))
    assert not fixed, f"fixed, remove from ALLOWED: {fixed}"


def bench_edges(edges: dict[Path, set[Path]]) -> set[tuple[str, str]]:
    bench = PACKAGE / "bench"
    return {(_name(a), _name(b)) for a, targets in edges.items() for b in targets
            if bench in b.parents and bench not in a.parents}


def test_only_the_benchmarks_import_the_benchmarks():
    found = bench_edges(graph())
    new = sorted(found - ALLOWED)
    assert not new, "the product imports relight.bench:\n" + "\n".join(f"  {a} -> {b}" for a, b in new)


def test_no_import_cycles():
    found = set(cycles(graph()))
    new = sorted(found - ALLOWED_CYCLES)
    assert not new, "import cycles between files:\n" + "\n".join(f"  {' <-> '.join(c)}" for c in new)
    fixed = sorted(ALLOWED_CYCLES - found)
    assert not fixed, f"fixed, remove from ALLOWED_CYCLES: {fixed}"


# The checker itself, on small trees it must judge right.
@pytest.mark.parametrize(
    "edges, expected",
    [
        ({"a": {"b"}, "b": {"a"}}, [("a", "b")]),
        ({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}, [("a", "b", "c")]),
        ({"a": {"b"}, "b": {"c"}, "c": set()}, []),
    ],
)
def test_cycle_finder(edges, expected):
    as_paths = {ROOT / k: {ROOT / v for v in vs} for k, vs in edges.items()}
    assert sorted(cycles(as_paths)) == expected


def test_import_parser_counts_function_level_and_relative_imports():
    source = PACKAGE / "render" / "probe.py"
    text = (
        "import os\nif False:\n    from relight.brdf import MODELS\n"
        "def f():\n    from relight.inverse import train\n    from . import shading\n"
        "    import relight.lighting.fit\n"
    )
    found = {_name(p) for p in imports(source, text)}
    assert found == {"relight/inverse/train.py", "relight/render/shading.py",
                     "relight/lighting/fit.py", "relight/brdf/__init__.py"}
    assert layer(source) == 3 and layer(PACKAGE / "render" / "cli.py") == CLI
