"""The package's floors only point down, and no module reaches into another's private names.

Floors, lowest first (docs/design.md, "Floors"): sim -> data -> models -> objectives -> training
-> serving -> evaluation -> analysis, then the leaves benchmarks and testing, which no floor
imports. A module may import its own floor and any floor below it; the top-level
modules (`anchoralign/__init__.py`, `anchoralign/paths.py`, `anchoralign/holds.py`) sit under every floor and import no
floor at all. Serving sits under evaluation because `eval.py policy=ws://...` evaluates through
its client. Imports inside functions count: a lazy import is still a dependency.

The walk reads the source with `ast` (nothing is imported), so it runs in the default tier.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "src" / "anchoralign"
FLOORS = ("sim", "data", "models", "objectives", "training", "serving", "evaluation", "analysis")
LEAVES = ("benchmarks", "testing")
BASE = -1  # anchoralign/__init__.py, anchoralign/paths.py, anchoralign/holds.py

# Known debt (issue 21), each entry "importer module -> imported name" with its reason; the comment
# above each group names the fix. An entry that no longer matches fails the test, so the list only
# shrinks.
ALLOWED: dict[tuple[str, str], str] = {}


def floor_of(module: str) -> int:
    parts = module.split(".")
    if len(parts) == 1 or (len(parts) == 2 and parts[1] not in FLOORS + LEAVES):
        return BASE
    if parts[1] in LEAVES:
        return len(FLOORS)
    return FLOORS.index(parts[1])


def module_name(path: Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def imports(path: Path) -> list[tuple[int, str, str | None]]:
    """(line, imported module, imported name or None) for every anchoralign import in `path`."""
    mod = module_name(path)
    package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name, None) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            out += [(node.lineno, target, a.name) for a in node.names]
    return [(line, t, n) for line, t, n in out if t == "anchoralign" or t.startswith("anchoralign.")]


def offences() -> list[tuple[str, str, str]]:
    """(file:line, importer, what) for each upward import and each private name taken from another module."""
    found = []
    for path in sorted(PKG.rglob("*.py")):
        mod = module_name(path)
        here = floor_of(mod)
        for line, target, name in imports(path):
            # `from anchoralign import data` names a floor through its package
            full = f"{target}.{name}" if name and name != "*" else target
            there = floor_of(full if target == "anchoralign" else target)
            where = f"{path.relative_to(PKG.parents[1])}:{line}"
            if there > here:
                found.append((where, mod, full))
            elif name and name.startswith("_") and not name.startswith("__") and target != mod:
                found.append((where, mod, full))
    return found


def test_the_walk_sees_the_package():
    # guards against a walk that finds nothing and so passes vacuously
    names = {module_name(p) for p in PKG.rglob("*.py")}
    assert {"anchoralign.data.schema", "anchoralign.training.module", "anchoralign.evaluation.runner"} <= names
    assert floor_of("anchoralign.sim.tabletop.env") < floor_of("anchoralign.data.schema") < floor_of("anchoralign.models.policy")
    assert floor_of("anchoralign.paths") == BASE and floor_of("anchoralign.benchmarks.flops") == len(FLOORS)
    assert any(t == "anchoralign.data.schema" for _, t, _ in imports(PKG / "models" / "policy.py"))


def test_floors_only_point_down_and_no_private_imports():
    found = offences()
    new = [f"{where}: {mod} imports {what}" for where, mod, what in found if (mod, what) not in ALLOWED]
    assert not new, "imports against the floors (docs/design.md, \"Floors\"):\n" + "\n".join(new)


def test_the_allowlist_only_holds_live_debt():
    live = {(mod, what) for _, mod, what in offences()}
    stale = sorted(f"{mod} -> {what}" for mod, what in ALLOWED if (mod, what) not in live)
    assert not stale, "fixed, so remove from ALLOWED in tests/test_architecture.py:\n" + "\n".join(stale)


@pytest.mark.parametrize("name", ["DIRECTION_WORDS", "SCATTER_WORDS", "ACTION_DIM", "CKPT_KEY"])
def test_one_home_per_constant(name):
    homes = []
    for path in sorted(PKG.rglob("*.py")):
        for node in ast.parse(path.read_text()).body:
            targets = node.targets if isinstance(node, ast.Assign) else [node.target] if isinstance(node, ast.AnnAssign) else []
            if any(isinstance(t, ast.Name) and t.id == name for t in targets):
                homes.append(module_name(path))
    assert len(homes) == 1, f"{name} is defined in {homes}: define it once and import it"


REPO = PKG.parents[1]
# Files that may cite design notes outside the repository (none: every citation names docs/design.md).
OUTSIDE_CITATIONS_ALLOWED: set[str] = set()


def _cited_files() -> list[Path]:
    return [p for top in ("src", "conf", "tests") for p in sorted((REPO / top).rglob("*"))
            if p.suffix in (".py", ".yaml") and p.is_file() and "__pycache__" not in p.parts]


def test_design_citations_name_sections_that_exist():
    import re

    design = (REPO / "docs" / "design.md").read_text()
    sections = set(re.findall(r"^#{2,3} (\d+(?:\.\d+)?)\.? ", design, flags=re.M))
    assert {"1", "4", "7.6"} <= sections
    missing, outside = [], []
    for p in _cited_files():
        rel = str(p.relative_to(REPO))
        for n, line in enumerate(p.read_text(errors="replace").splitlines(), 1):
            for cite in re.findall(r"docs/design\.md`*((?:,? ?§\d+(?:\.\d+)?(?:-\d+(?:\.\d+)?)?)+)", line):
                for num in re.findall(r"§(\d+(?:\.\d+)?)", cite) + re.findall(r"-(\d+(?:\.\d+)?)", cite):
                    if num not in sections:
                        missing.append(f"{rel}:{n}: §{num}")
            if rel not in OUTSIDE_CITATIONS_ALLOWED and re.search(
                    r"DESIGN\.md|benchmarks\.md|framework_anchors\.md|vla_adapter_starvla\.md|local_slurm\.md", line):
                outside.append(f"{rel}:{n}")
    assert not missing, "citations of docs/design.md sections that do not exist:\n" + "\n".join(missing)
    assert not outside, "citations of design notes that are not in the repository:\n" + "\n".join(outside)
