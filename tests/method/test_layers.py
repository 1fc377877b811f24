"""The layers of the package (README "Development"): imports only point down, and core / io / data never load
nerfstudio. Also the lint (``ruff check``) the repository is kept to."""

import ast
import importlib.util
import pkgutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
PACKAGE = REPO / "cues3d_ns"
LAYERS = ("core", "io", "data", "method", "runs", "cli")
"""Lowest first: a module may import from its own layer and the layers before it."""


def _layer_modules():
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE)
        if len(rel.parts) > 1:  # top-level modules are the old paths' one-line aliases (and __init__)
            yield rel.parts[0], path


def _imported_modules(tree: ast.AST):
    """Every ``cues3d_ns`` module a file imports, at module level or inside functions, with its line."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, node.lineno
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module == "cues3d_ns":
                for alias in node.names:
                    yield f"cues3d_ns.{alias.name}", node.lineno
            else:
                yield node.module, node.lineno


def test_every_module_is_in_a_layer():
    top = sorted(p.stem for p in PACKAGE.glob("*.py") if p.stem != "__init__")
    for name in top:
        text = (PACKAGE / f"{name}.py").read_text()
        assert len(text.splitlines()) <= 12 and "Old path" in text, f"cues3d_ns/{name}.py is not an old-path alias"
    assert sorted(p.name for p in PACKAGE.iterdir() if p.is_dir() and p.name != "__pycache__") == sorted(LAYERS)


def test_no_module_imports_from_a_higher_layer():
    problems = []
    for layer, path in _layer_modules():
        for name, line in _imported_modules(ast.parse(path.read_text())):
            parts = name.split(".")
            if parts[0] == "nerfstudio" and LAYERS.index(layer) < LAYERS.index("method"):
                problems.append(f"{path.relative_to(REPO)}:{line} imports {name} (no nerfstudio below method/)")
            if parts[0] != "cues3d_ns" or len(parts) < 2:
                continue
            if parts[1] not in LAYERS:
                problems.append(f"{path.relative_to(REPO)}:{line} imports the old path {name}")
            elif LAYERS.index(parts[1]) > LAYERS.index(layer):
                problems.append(f"{path.relative_to(REPO)}:{line} ({layer}) imports {name} ({parts[1]})")
    assert not problems, "\n".join(problems)


def test_core_imports_only_core():
    for layer, path in _layer_modules():
        if layer != "core":
            continue
        for name, line in _imported_modules(ast.parse(path.read_text())):
            if name.startswith("cues3d_ns"):
                assert name.startswith("cues3d_ns.core"), f"{path.relative_to(REPO)}:{line} imports {name}"


def test_core_io_data_load_without_nerfstudio():
    """In a fresh interpreter: import core, io, data and every module in them; nerfstudio must not be loaded."""
    names = []
    for layer in ("core", "io", "data"):
        pkg = importlib.import_module(f"cues3d_ns.{layer}")
        names.append(pkg.__name__)
        names += [m.name for m in pkgutil.walk_packages(pkg.__path__, f"{pkg.__name__}.")]
    assert len(names) > 20, names
    code = ("import importlib, sys\n"
            f"for name in {names!r}:\n"
            "    importlib.import_module(name)\n"
            "loaded = sorted(m for m in sys.modules if m == 'nerfstudio' or m.startswith('nerfstudio.'))\n"
            "print(loaded)\n"
            "sys.exit(1 if loaded else 0)\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=REPO)
    assert proc.returncode == 0, f"nerfstudio loaded by core/io/data: {proc.stdout[-2000:]}{proc.stderr[-2000:]}"


def test_ruff_check_passes():
    if importlib.util.find_spec("ruff") is None:
        pytest.skip("ruff is not installed (pip install -e '.[test]')")
    proc = subprocess.run([sys.executable, "-m", "ruff", "check", "cues3d_ns", "tests", "benchmarks"],
                          capture_output=True, text=True, cwd=REPO, timeout=300)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
