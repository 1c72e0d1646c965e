"""The layout: layers without import cycles, short units, the CLI inside the package."""

from __future__ import annotations

import ast
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = sorted([*(ROOT / "cubli_sysid").rglob("*.py"), *(ROOT / "cli").rglob("*.py")])

#: Longest library function [lines of code: its docstring not counted] and module [lines].
MAX_FUNCTION_LINES = 100
MAX_MODULE_LINES = 800


def _import_graph():
    grimp = pytest.importorskip("grimp")
    return grimp.build_graph("cubli_sysid", "cli")


def test_no_import_cycle_between_modules():
    """Strongly connected components of the module import graph (lazy imports included)
    are single modules."""
    g = _import_graph()
    mods = sorted(g.modules)
    adj = {m: sorted(x for x in g.find_modules_directly_imported_by(m) if x in g.modules)
           for m in mods}
    index, low, stack, on, cycles = {}, {}, [], set(), []

    def visit(v: str) -> None:  # Tarjan
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in adj[v]:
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
                cycles.append(sorted(comp))

    sys.setrecursionlimit(max(10_000, sys.getrecursionlimit()))
    for m in mods:
        if m not in index:
            visit(m)
    assert len(mods) > 60 and "cli.main" in mods  # the graph really holds the package
    assert cycles == []


def test_layers_contract_passes():
    """``lint-imports`` (the contracts in pyproject.toml) as CI runs it."""
    pytest.importorskip("importlinter")
    r = subprocess.run([sys.executable, "-c", "from importlinter.cli import lint_imports_command;"
                        "lint_imports_command()"], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    assert "0 broken" in r.stdout


def _layer_modules() -> set[str]:
    """The module names of the layers contract of pyproject.toml."""
    contracts = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]
    (layers,) = [c["layers"] for c in contracts["contracts"] if c["type"] == "layers"]
    return {m.strip().strip("()") for layer in layers
            for m in layer.replace("|", ":").split(":")}


def test_every_top_level_module_is_in_a_layer():
    """Every module and subpackage directly under cubli_sysid/ (and the CLI) has a place in
    the layers contract, and the contract names no module that does not exist: a module
    left out would be checked by no layer."""
    pkg = ROOT / "cubli_sysid"
    tops = {f"cubli_sysid.{p.stem}" for p in pkg.glob("*.py") if p.stem != "__init__"}
    tops |= {f"cubli_sysid.{p.parent.name}" for p in pkg.glob("*/__init__.py")}
    listed = _layer_modules()
    assert tops - listed == set()
    assert "cli" in listed and listed - tops == {"cli"}


def test_no_function_or_module_too_long():
    long_functions, long_modules = [], []
    for p in SOURCES:
        text = p.read_text()
        if len(text.splitlines()) > MAX_MODULE_LINES:
            long_modules.append(f"{p.relative_to(ROOT)}: {len(text.splitlines())}")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                doc = node.body[0]
                if isinstance(doc, ast.Expr) and isinstance(doc.value, ast.Constant) \
                        and isinstance(doc.value.value, str):
                    n -= doc.end_lineno - doc.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    long_functions.append(f"{p.relative_to(ROOT)}:{node.name}: {n}")
    assert long_functions == [] and long_modules == []


def test_every_package_is_installed_and_no_top_level_cli():
    """pyproject's package list holds every package of the tree, the CLI as a subpackage."""
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(cfg["packages"])
    found = {".".join(p.parent.relative_to(ROOT).parts)
             for p in (ROOT / "cubli_sysid").rglob("__init__.py")}
    assert found <= listed
    assert "cli" not in listed and "cubli_sysid.cli" in listed
    assert cfg["package-dir"]["cubli_sysid.cli"] == "cli"
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts["cubli-sysid"] == "cubli_sysid.cli.main:main"


def test_built_wheel_has_no_top_level_cli(tmp_path):
    """The wheel as pip builds it: cubli_sysid/cli/ inside the package, no cli/ beside it."""
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
                        "-q", "-w", str(tmp_path), str(ROOT)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    (wheel,) = tmp_path.glob("cubli_sysid-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert tops == {"cubli_sysid"}
    assert "cubli_sysid/cli/main.py" in names
    assert "cubli_sysid/data/params/cubli-edge-nominal.toml" in names
    entry = [n for n in names if n.endswith("entry_points.txt")]
    text = zipfile.ZipFile(wheel).read(entry[0]).decode()
    assert "cubli_sysid.cli.main:main" in text


def test_python_m_cubli_sysid_runs_the_cli():
    r = subprocess.run([sys.executable, "-m", "cubli_sysid", "--version"], capture_output=True,
                       text=True, cwd=ROOT.parent)
    assert r.returncode == 0 and r.stdout.startswith("cubli-sysid ")
