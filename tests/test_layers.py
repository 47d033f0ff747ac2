"""The package's structure: imports go one way through the layers, without cycles; importing the
package loads no optional part; no module grows past the size a reader can hold.

Layers, lowest first (a module may import its own layer and the ones below, never above):

0. core: ``physics``, ``checks``, ``image_types``, ``io`` (atomic writes), ``metrics``,
   ``_version``;
1. models: ``estimators`` (not ``estimators.api`` nor the package's facade), ``lighting``,
   ``scenes``; these three are siblings and import none of each other;
2. image-level API: ``render``/``relight``/``fit_lighting`` (``relighting``), ``estimate``
   (``estimators.api``), ``ground_truth``, the latent path's core (``latent``), ``cache``;
3. transforms: ``transforms``, ``config``, ``latent.relight``;
4. applications: ``adapters``, ``datasets``, ``files``, ``bench``, ``cli`` (+ ``cli_common``),
   ``demo``, the package itself.

Imports are read from the source (ast), module-level and inside functions alike (a lazy import
is still a dependency); only the bodies of module ``__getattr__`` functions are skipped, where
deprecated names are forwarded to their new homes.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "physlit_aug"

TIERS: dict[str, int] = {
    "physlit_aug._version": 0,
    "physlit_aug.checks": 0,
    "physlit_aug.image_types": 0,
    "physlit_aug.io": 0,
    "physlit_aug.metrics": 0,
    "physlit_aug.physics": 0,
    "physlit_aug.estimators": 1,
    "physlit_aug.lighting": 1,
    "physlit_aug.scenes": 1,
    "physlit_aug.estimators.api": 2,
    "physlit_aug.relighting": 2,
    "physlit_aug.ground_truth": 2,
    "physlit_aug.latent": 2,
    "physlit_aug.cache": 2,
    "physlit_aug.transforms": 3,
    "physlit_aug.config": 3,
    "physlit_aug.latent.relight": 3,
    "physlit_aug": 4,
    "physlit_aug.__main__": 4,
    "physlit_aug.adapters": 4,
    "physlit_aug.datasets": 4,
    "physlit_aug.files": 4,
    "physlit_aug.bench": 4,
    "physlit_aug.cli": 4,
    "physlit_aug.cli_common": 4,
    "physlit_aug.demo": 4,
}
"""Layer of each module: the entry of its longest dotted prefix."""

FACADES = {"physlit_aug.estimators": 2}
"""Package ``__init__`` files on another layer than their modules: the estimators' facade
re-exports ``estimate`` (layer 2) with the estimators."""

SIBLINGS = ("physlit_aug.estimators", "physlit_aug.lighting", "physlit_aug.scenes")
"""Layer-1 subpackages that must not import each other."""

SIZE_LIMITS = {"physlit_aug": 700, "training": 800}
"""Largest module, in lines, per folder."""

SIZE_ALLOWED: set[str] = set()
"""Modules allowed over the limit while being split (none now)."""


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def package_modules() -> dict[str, Path]:
    return {module_name(path): path for path in sorted(PACKAGE.rglob("*.py"))}


def tier(module: str) -> int:
    if module in FACADES:
        return FACADES[module]
    prefix = module
    while prefix:
        if prefix in TIERS:
            return TIERS[prefix]
        prefix = prefix.rpartition(".")[0]
    raise AssertionError(f"{module} has no layer: add it to TIERS in {__file__}")


def imported_modules(tree: ast.Module, module: str, is_package: bool,
                     modules: set[str]) -> set[str]:
    """The physlit_aug modules ``tree`` imports: ``import a.b`` is ``a.b``; ``from a import b``
    is ``a.b`` where that is a module, else ``a``. Parent packages a dotted import runs on the
    way are not counted. The bodies of module-level ``__getattr__`` are skipped."""
    skipped = {id(node) for top in tree.body
               if isinstance(top, ast.FunctionDef) and top.name == "__getattr__"
               for node in ast.walk(top)}
    names: set[str] = set()
    for node in ast.walk(tree):
        if id(node) in skipped:
            continue
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".") if is_package else module.split(".")[:-1]
                base = base[:len(base) - (node.level - 1)]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module or ""
            for alias in node.names:
                leaf = f"{source}.{alias.name}"
                names.add(leaf if leaf in modules else source)
    return {name for name in names if name in modules and name != module}


def import_graph() -> dict[str, set[str]]:
    modules = package_modules()
    return {name: imported_modules(ast.parse(path.read_text()), name,
                                   path.name == "__init__.py", set(modules))
            for name, path in modules.items()}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for other in graph.get(node, ()):
            if other not in index:
                visit(other)
                low[node] = min(low[node], low[other])
            elif other in on_stack:
                low[node] = min(low[node], index[other])
        if low[node] == index[node]:
            component = []
            while True:
                item = stack.pop()
                on_stack.discard(item)
                component.append(item)
                if item == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10_000))
    for node in sorted(graph):
        if node not in index:
            visit(node)
    return found


def upward_imports(graph: dict[str, set[str]]) -> list[str]:
    """Imports from a lower layer into a higher one, and between layer-1 siblings."""
    bad = []
    for source, targets in sorted(graph.items()):
        for target in sorted(targets):
            if tier(source) < tier(target):
                bad.append(f"{source} (layer {tier(source)}) -> {target} (layer {tier(target)})")
            group = next((s for s in SIBLINGS if source == s or source.startswith(s + ".")), None)
            other = next((s for s in SIBLINGS if target == s or target.startswith(s + ".")), None)
            if (group and other and group != other and tier(source) == tier(target) == 1):
                bad.append(f"{source} -> {target} (sibling subpackages)")
    return bad


def test_the_import_graph_has_no_cycles() -> None:
    found = cycles(import_graph())
    assert found == [], f"{len(found)} import cycles: {found}"


def test_no_module_imports_a_higher_layer() -> None:
    bad = upward_imports(import_graph())
    assert bad == [], f"{len(bad)} imports against the layers:\n" + "\n".join(bad)


def test_the_checks_find_a_cycle_and_an_upward_import() -> None:
    graph = {"physlit_aug.physics.a": {"physlit_aug.transforms"},
             "physlit_aug.transforms": {"physlit_aug.physics.a"},
             "physlit_aug.lighting.x": {"physlit_aug.scenes.y"}, "physlit_aug.scenes.y": set()}
    assert cycles(graph) == [["physlit_aug.physics.a", "physlit_aug.transforms"]]
    assert len(upward_imports(graph)) == 2


def test_a_lazy_import_counts_and_a_deprecation_shim_does_not() -> None:
    tree = ast.parse("def f():\n    from physlit_aug import transforms\n"
                     "def __getattr__(name):\n    from physlit_aug import cli\n")
    names = imported_modules(tree, "physlit_aug.physics.x", False,
                             {"physlit_aug.transforms", "physlit_aug.cli"})
    assert names == {"physlit_aug.transforms"}


def test_importing_the_package_loads_no_optional_part() -> None:
    code = ("import sys, physlit_aug as pa; loaded = sorted(m for m in sys.modules if m.split('.')"
            "[0] in ('kornia', 'albumentations', 'torchvision', 'matplotlib', 'transformers')"
            " or m.startswith('physlit_aug.bench') or m.startswith('physlit_aug.adapters'));"
            " print(loaded); assert pa.bench.build is not None")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            cwd=ROOT, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]"


@pytest.mark.parametrize("folder", sorted(SIZE_LIMITS))
def test_no_module_is_over_its_size_limit(folder: str) -> None:
    limit = SIZE_LIMITS[folder]
    over = {}
    for path in sorted((ROOT / folder).rglob("*.py")):
        relative = path.relative_to(ROOT).as_posix()
        lines = len(path.read_text().splitlines())
        if lines > limit and relative not in SIZE_ALLOWED:
            over[relative] = lines
    assert over == {}, f"modules over {limit} lines: {over}"


def top_level_imports(path: Path) -> set[str]:
    """First components of every module a file imports (module level and in functions)."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize(("folder", "other"), [("benchmarks", "training"),
                                               ("training", "benchmarks")])
def test_training_and_benchmarks_import_the_library_not_each_other(folder: str,
                                                                   other: str) -> None:
    bad = sorted(path.relative_to(ROOT).as_posix() for path in (ROOT / folder).rglob("*.py")
                 if other in top_level_imports(path))
    assert bad == [], f"{folder}/ files importing {other}/: {bad}"
