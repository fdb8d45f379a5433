"""The layer table of docs/architecture.md holds: every module of ewbd/, sim_backend/ and
firmware_protocol/ sits in exactly one layer, and no module imports a higher layer, takes part in
an import circle, or uses another module's private name.

Imports are read from the source (ast), lazy ones inside functions included: a lazy import is
still a dependency. An exception is allowed only where the table's "Exceptions" list names the
pair with a reason.
"""
from __future__ import annotations

import ast
import re
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("ewbd", "sim_backend", "firmware_protocol")
ARCHITECTURE = ROOT / "docs" / "architecture.md"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def project_modules() -> dict[str, Path]:
    return {_module_name(p): p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))}


@dataclass(frozen=True)
class Use:
    importer: str
    imported: str          # the module the name comes from
    name: str | None       # the name taken from it (None: the module itself)
    line: int


def _resolve(importer: str, path: Path, node: ast.ImportFrom) -> str:
    if node.level == 0:
        return node.module or ""
    package = importer if path.name == "__init__.py" else importer.rpartition(".")[0]
    for _ in range(node.level - 1):
        package = package.rpartition(".")[0]
    return f"{package}.{node.module}" if node.module else package


def uses(modules: dict[str, Path]) -> list[Use]:
    """Every import of a project module, and every attribute taken from an imported module."""
    out: list[Use] = []
    for name, path in modules.items():
        tree = ast.parse(path.read_text(), str(path))
        aliases: dict[str, str] = {}  # local name -> project module it is bound to
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.split(".")[0] in PACKAGES:
                        out.append(Use(name, a.name, None, node.lineno))
                        # `import a.b` binds a; `import a.b as c` binds c to a.b
                        aliases[a.asname or a.name.split(".")[0]] = a.name if a.asname else a.name.split(".")[0]
            elif isinstance(node, ast.ImportFrom):
                base = _resolve(name, path, node)
                if base.split(".")[0] not in PACKAGES:
                    continue
                for a in node.names:
                    full = f"{base}.{a.name}"
                    if full in modules:  # a submodule
                        out.append(Use(name, full, None, node.lineno))
                        aliases[a.asname or a.name] = full
                    else:
                        out.append(Use(name, base, a.name, node.lineno))
        for node in ast.walk(tree):  # module.attribute on an imported project module
            if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases:
                out.append(Use(name, aliases[node.value.id], node.attr, node.lineno))
    return out


def _private(part: str) -> bool:
    return part.startswith("_") and not (part.startswith("__") and part.endswith("__"))


def layer_table() -> tuple[dict[str, int], list[tuple[int, str]], set[tuple[str, str]]]:
    """(module -> layer, the table's (layer, entry) rows, allowed exceptions (importer, imported))."""
    text = ARCHITECTURE.read_text()
    section = text.split("## Layers", 1)[1]
    entries: list[tuple[int, str]] = []
    exceptions: set[tuple[str, str]] = set()
    for line in section.splitlines():
        m = re.match(r"\|\s*(\d+)\s*\|[^|]*\|(.*)\|\s*$", line)
        if m:
            entries += [(int(m.group(1)), e) for e in re.findall(r"`([\w.*]+)`", m.group(2))]
        x = re.match(r"\|\s*`([\w.]+)`\s*\|\s*`([\w.]+)`\s*\|\s*\S.*\|\s*$", line)
        if x:
            exceptions.add((x.group(1), x.group(2)))
        if line.startswith("## ") and not line.startswith("## Layers"):
            break
    modules = project_modules()
    layer: dict[str, int] = {}
    for mod in modules:
        hits = [lv for lv, e in entries
                if e == mod or (e.endswith(".*") and (mod == e[:-2] or mod.startswith(e[:-1])))]
        exact = [lv for lv, e in entries if e == mod]
        if exact:
            hits = exact  # a module named on its own overrides its package's pattern
        if len(set(hits)) == 1:
            layer[mod] = hits[0]
    return layer, entries, exceptions


def test_every_module_in_exactly_one_layer():
    layer, entries, _ = layer_table()
    modules = project_modules()
    missing = sorted(set(modules) - set(layer))
    assert not missing, f"modules in no layer (or in two) of docs/architecture.md: {missing}"
    stale = sorted(e for _, e in entries if not e.endswith(".*") and e not in modules)
    assert not stale, f"docs/architecture.md names modules that do not exist: {stale}"


def _owner(imported: str, modules: dict[str, Path]) -> str:
    while imported not in modules and "." in imported:
        imported = imported.rpartition(".")[0]
    return imported


def test_no_import_of_a_higher_layer():
    layer, _, exceptions = layer_table()
    modules = project_modules()
    bad = []
    for u in uses(modules):
        target = _owner(u.imported, modules)
        if target in layer and u.importer in layer and layer[target] > layer[u.importer] \
                and (u.importer, target) not in exceptions:
            bad.append(f"{u.importer} (layer {layer[u.importer]}) line {u.line} imports {target} "
                       f"(layer {layer[target]})")
    assert not bad, "upward imports:\n" + "\n".join(sorted(set(bad)))


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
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


def test_no_import_circle():
    modules = project_modules()
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for u in uses(modules):
        target = _owner(u.imported, modules)
        if target != u.importer and target in modules:
            graph[u.importer].add(target)
    circles = _cycles(graph)
    assert not circles, f"import circles: {circles}"


def test_no_private_name_of_another_module():
    modules = project_modules()
    bad = []
    for u in uses(modules):
        target = _owner(u.imported, modules)
        if target == u.importer:
            continue
        if u.name is not None and _private(u.name) and f"{target}.{u.name}" not in modules:
            bad.append(f"{u.importer} line {u.line}: {target}.{u.name}")
        # a private module is its package's own: importable from inside that package only
        parts = target.split(".")
        for i, part in enumerate(parts):
            if _private(part) and not u.importer.startswith(".".join(parts[:i]) + "."):
                bad.append(f"{u.importer} line {u.line}: private module {target}")
                break
    assert not bad, "private names used from outside:\n" + "\n".join(sorted(set(bad)))


@pytest.mark.parametrize("case", ["upward", "circle", "private"])
def test_the_checks_catch_what_they_are_for(case, tmp_path, monkeypatch):
    """The checks above are not vacuous: each fails on a tree that breaks its rule."""
    src = {
        "upward": {"ewbd/errors.py": "from ewbd.cli import main\n"},
        "circle": {"ewbd/errors.py": "def f():\n    from ewbd.events import Level\n",
                   "ewbd/events.py": "from ewbd.errors import EwbdError\n"},
        "private": {"ewbd/errors.py": "from ewbd.config import _merge\n"},
    }[case]
    for pkg in PACKAGES:
        (tmp_path / pkg).mkdir()
        (tmp_path / pkg / "__init__.py").write_text("")
    for rel in ("ewbd/cli.py", "ewbd/config.py", "ewbd/events.py", "ewbd/errors.py"):
        (tmp_path / rel).write_text("")
    for rel, text in src.items():
        (tmp_path / rel).write_text(text)
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "architecture.md").write_text(
        "## Layers\n\n| layer | what | modules |\n|---|---|---|\n"
        "| 1 | foundations | `ewbd`, `ewbd.errors`, `ewbd.events`, `ewbd.config`, `sim_backend`, "
        "`firmware_protocol` |\n| 8 | the CLI | `ewbd.cli` |\n")
    monkeypatch.setitem(globals(), "ROOT", tmp_path)
    monkeypatch.setitem(globals(), "ARCHITECTURE", tmp_path / "docs" / "architecture.md")
    check = {"upward": test_no_import_of_a_higher_layer, "circle": test_no_import_circle,
             "private": test_no_private_name_of_another_module}[case]
    with pytest.raises(AssertionError):
        check()
    test_every_module_in_exactly_one_layer()
