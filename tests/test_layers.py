"""The layers of gridswarm import only downward (gridswarm/__init__.py): read every module's
imports from its source and check each against the layer table. Fails naming the module, the
line and the import at fault. One exception, named here: the root package's facade may load the
Python API (layer 4) inside a function, on first use of one of its names (``gs.run``), never when
the package is imported."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = {
    "gridswarm": "gridswarm",
    "plant": "gridswarm.plant",
    "agents": "gridswarm.agents",
    "dso": "gridswarm.dso",
    "bridge": "gridswarm.bridge",
}
WIRE = {
    "gridswarm.bridge.messages",
    "gridswarm.bridge.keys",
    "gridswarm.bridge.session",
    "gridswarm.bridge.links",
    "gridswarm.bridge.routes",
    "gridswarm.bridge.lag",
    "gridswarm.bridge.access",
}
SKELETON = "gridswarm.bridge.role"
FACADE = {("gridswarm", "gridswarm.app.api")}  # (module, what it may import lazily, inside a function)
MIDDLEWARE = {"zenoh", "mcap", "rerun"}  # what layer 1 must not import


def layer(module: str) -> int:
    """0 shared basics, 1 models and laws, 2 wire, 3 roles, 4 application."""
    if module in ("gridswarm", "gridswarm.errors") or module.startswith("gridswarm.scenarios"):
        return 0
    if module.startswith("gridswarm.app") or module == "gridswarm.__main__":
        return 4
    if module in WIRE:
        return 2
    if module.startswith("gridswarm.bridge") or module.rsplit(".", 1)[-1] == "role":
        return 3
    return 1


def sublayer(module: str) -> int:
    """Order inside layer 1: the plant, then the laws and the plan, then the scenario loader."""
    return 0 if module.startswith("gridswarm.plant") else 2 if module.startswith("gridswarm.scenario") else 1


def modules():
    for folder, package in FOLDERS.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            rel = path.relative_to(ROOT / folder).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            if folder == "gridswarm" and parts and parts[0] in ("plant", "agents", "dso", "bridge"):
                continue
            yield ".".join([package, *parts]), path


def imports(module: str, path: Path):
    """(line, imported module, inside a function) of every import in the file, relative ones resolved."""
    tree = ast.parse(path.read_text())
    package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    body = {
        n
        for f in ast.walk(tree)
        if isinstance(f, (ast.FunctionDef, ast.AsyncFunctionDef))
        for n in range(f.lineno, (f.end_lineno or f.lineno) + 1)
    }
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield node.lineno, a.name, node.lineno in body
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(up + ([base] if base else []))
            subs = [f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in ALL]
            if len(subs) < len(node.names):  # "from gridswarm.bridge import messages" imports only the module
                yield node.lineno, base, node.lineno in body
            for sub in subs:
                yield node.lineno, sub, node.lineno in body


ALL = {m for m, _ in modules()}


def violations():
    for module, path in modules():
        mine = layer(module)
        for line, target, lazy in imports(module, path):
            shown = path.relative_to(ROOT) if path.is_relative_to(ROOT) else path
            where = f"{shown}:{line}: {module} (layer {mine}) imports {target}"
            top = target.split(".")[0]
            if top in MIDDLEWARE and mine <= 1:
                yield f"{where}: models and laws import no middleware"
            if not target.startswith("gridswarm"):
                continue
            theirs = layer(target)
            if (module, target) in FACADE and lazy:
                continue
            if theirs > mine:
                yield f"{where} (layer {theirs}): layers import only downward"
            elif mine == theirs == 1 and sublayer(target) > sublayer(module):
                yield f"{where}: inside layer 1 the plant comes first, then the laws and plans, then the scenario"
            elif mine == theirs == 3 and target != SKELETON and target.rsplit(".", 1)[0] != module.rsplit(".", 1)[0]:
                yield f"{where}: a role imports the skeleton, never another role"


def test_every_module_is_classified():
    assert {
        "gridswarm.plant.model",
        "gridswarm.plant.role",
        "gridswarm.agents.secondary",
        "gridswarm.bridge.messages",
        "gridswarm.bridge.role",
        "gridswarm.app.cli",
        "gridswarm.scenario.swarm",
    } <= ALL
    assert [
        layer(m)
        for m in ("gridswarm.plant.model", "gridswarm.bridge.links", "gridswarm.agents.role", "gridswarm.app.launcher")
    ] == [1, 2, 3, 4]


@pytest.mark.slow
def test_layers_import_only_downward():
    bad = list(violations())
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize(
    "module, target, word",
    [
        ("gridswarm.plant.model", "gridswarm.bridge.messages", "downward"),
        ("gridswarm.agents.secondary", "zenoh", "middleware"),
        ("gridswarm.plant.network", "gridswarm.agents.graph", "plant comes first"),
        ("gridswarm.agents.role", "gridswarm.plant.role", "another role"),
    ],
)
def test_the_checker_catches_each_kind(tmp_path, monkeypatch, module, target, word):
    """Each rule fires on a module that breaks it (the check itself can fail)."""
    fake = tmp_path / "fake.py"
    fake.write_text(f"import {target}\n")
    monkeypatch.setattr(f"{__name__}.modules", lambda: iter([(module, fake)]))
    bad = list(violations())
    assert len(bad) == 1 and word in bad[0]


def test_the_facade_loads_the_api_only_on_first_use(tmp_path, monkeypatch):
    """gridswarm/__init__.py may import gridswarm.app.api inside a function, nothing else of layer 4
    and nothing of it at import time."""
    fake = tmp_path / "fake.py"
    fake.write_text(
        "def __getattr__(name):\n"
        "    from gridswarm.app import api\n"
        "    from gridswarm.app import cli\n"
        "\n\n"
        "from gridswarm.app import api\n"
    )
    monkeypatch.setattr(f"{__name__}.modules", lambda: iter([("gridswarm", fake)]))
    assert sorted(b.split(":")[1] for b in violations()) == ["3", "6"]
