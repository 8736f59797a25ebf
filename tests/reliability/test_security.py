"""Security rules as a test over the source tree (DESIGN.md: never pickle): no unpickling reader
(pickle/marshal/dill/joblib load, numpy's allow_pickle=True, torch.load without
weights_only=True), no yaml.load without a safe loader, no shell=True, os.system, eval or exec
anywhere in relight/. Names from a data file that become paths are confined to their folder:
tests/reliability's corpus writes COLMAP names with '../' and absolute names."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[2] / "relight"
UNPICKLERS = {("pickle", "load"), ("pickle", "loads"), ("pickle", "Unpickler"), ("marshal", "load"),
              ("marshal", "loads"), ("dill", "load"), ("dill", "loads"), ("joblib", "load"),
              ("pandas", "read_pickle"), ("pd", "read_pickle"), ("cPickle", "load"), ("shelve", "open")}
SAFE_YAML_LOADERS = {"SafeLoader", "CSafeLoader", "BaseLoader"}


def _dotted(node: ast.AST) -> str:
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):
        return f"{_dotted(node.value)}.{node.attr}"
    return ""


def _keyword(call: ast.Call, name: str):
    return next((k.value for k in call.keywords if k.arg == name), None)


def _is_true(node) -> bool:
    return isinstance(node, ast.Constant) and node.value is True


def violations(source: str, filename: str = "<source>") -> list[str]:
    """Each forbidden call in `source`, as "file:line: what"."""
    found = []
    for node in ast.walk(ast.parse(source, filename)):
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            names = [a.name for a in node.names]
            module = getattr(node, "module", None) or ""
            if {"pickle", "cPickle", "dill", "marshal", "shelve"} & ({module} | set(names)):
                found.append(f"{filename}:{node.lineno}: imports an unpickler")
            continue
        if not isinstance(node, ast.Call):
            continue
        name = _dotted(node.func)
        parts = tuple(name.split("."))
        what = None
        if parts[-2:] in UNPICKLERS:
            what = f"{name}: unpickling"
        elif name.endswith("torch.load"):
            if not _is_true(_keyword(node, "weights_only")):
                what = "torch.load without weights_only=True"
        elif parts[-2:] in {("yaml", "load"), ("yaml", "load_all")}:
            loader = _keyword(node, "Loader") or (node.args[1] if len(node.args) > 1 else None)
            if _dotted(loader).split(".")[-1] not in SAFE_YAML_LOADERS:
                what = f"{name} without a safe loader (use yaml.safe_load)"
        elif parts[-2:] in {("yaml", "unsafe_load"), ("yaml", "full_load"), ("yaml", "unsafe_load_all")}:
            what = f"{name}: unsafe YAML"
        elif parts[-1] == "load" and parts[0] in {"np", "numpy"} and _is_true(_keyword(node, "allow_pickle")):
            what = "numpy load with allow_pickle=True"
        elif _is_true(_keyword(node, "shell")):
            what = f"{name}(shell=True)"
        elif name in {"os.system", "os.popen", "eval", "exec"}:
            what = f"{name}: runs a string"
        if what:
            found.append(f"{filename}:{node.lineno}: {what}")
    return found


def test_the_package_has_no_unsafe_reader_or_shell():
    files = sorted(PACKAGE.rglob("*.py"))
    assert len(files) > 50
    found = [v for path in files for v in violations(path.read_text(), str(path.relative_to(PACKAGE.parent)))]
    assert not found, "\n".join(found)


@pytest.mark.parametrize("source", [
    "import pickle\npickle.load(f)",
    "import torch\ntorch.load('x.pt')",
    "import torch\ntorch.load('x.pt', weights_only=False)",
    "import yaml\nyaml.load(text)",
    "import yaml\nyaml.load(text, Loader=yaml.FullLoader)",
    "import yaml\nyaml.unsafe_load(text)",
    "import numpy as np\nnp.load('a.npy', allow_pickle=True)",
    "import subprocess\nsubprocess.run('ls', shell=True)",
    "import os\nos.system('ls')",
    "eval('1 + 1')",
])
def test_the_checker_finds_each_rule(source):
    assert violations(source)


@pytest.mark.parametrize("source", [
    "import torch\ntorch.load('x.pt', weights_only=True)",
    "import yaml\nyaml.safe_load(text)",
    "import yaml\nyaml.load(text, Loader=yaml.SafeLoader)",
    "import numpy as np\nnp.load('a.npz')",
    "import subprocess\nsubprocess.run(['ls'], check=True)",
])
def test_the_checker_allows_the_safe_forms(source):
    assert not violations(source)
