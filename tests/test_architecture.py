"""The dependency rule, checked from the source: no import cycle, no reach into another module's private
names, layers that only import downwards (BUILD_NOTES.md, "Architecture")."""
import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGES = ("dmf", "experiments", "benchmarks", "tests")
# NamedTuple's public API has leading underscores.
NAMEDTUPLE_API = {"_replace", "_asdict", "_fields", "_make", "_field_defaults"}


def _module_name(path: pathlib.Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _sources() -> dict[str, tuple[pathlib.Path, ast.Module]]:
    out = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            out[_module_name(path)] = (path, ast.parse(path.read_text(), str(path)))
    return out


SOURCES = _sources()


def _is_package(name: str) -> bool:
    return (ROOT / pathlib.Path(*name.split(".")) / "__init__.py").is_file()


def _resolve(module: str, node: ast.ImportFrom) -> str:
    if not node.level:
        return node.module or ""
    base = module.split(".")
    if not _is_package(module):
        base = base[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _imports(module: str, tree: ast.Module):
    """(target module, imported name or None, line) for every import in the file, at any depth."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, None, node.lineno
        elif isinstance(node, ast.ImportFrom):
            target = _resolve(module, node)
            for alias in node.names:
                sub = f"{target}.{alias.name}"
                if sub in SOURCES:
                    yield sub, None, node.lineno
                else:
                    yield target, alias.name, node.lineno


def _ours(name: str) -> bool:
    return name.split(".")[0] in PACKAGES


def _graph() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {m: set() for m in SOURCES}
    for module, (_, tree) in SOURCES.items():
        for target, _, _ in _imports(module, tree):
            if _ours(target) and target in SOURCES and target != module:
                graph[module].add(target)
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_source_tree_is_found():
    assert "dmf" in SOURCES and len(SOURCES) > 30


def test_no_import_cycle():
    assert _cycles(_graph()) == []


def test_the_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_import_of_another_modules_private_name():
    bad = []
    for module, (path, tree) in SOURCES.items():
        for target, name, line in _imports(module, tree):
            if _ours(target) and name and name.startswith("_") and not name.startswith("__"):
                bad.append(f"{path.relative_to(ROOT)}:{line}: from {target} import {name}")
    assert bad == []


def test_no_private_attribute_of_another_object():
    """`other._name` reaches into another module or object; only self/cls may use their own privates."""
    bad = []
    for module, (path, tree) in SOURCES.items():
        for node in ast.walk(tree):
            if not isinstance(node, ast.Attribute):
                continue
            attr = node.attr
            if not attr.startswith("_") or attr.startswith("__") or attr in NAMEDTUPLE_API:
                continue
            if isinstance(node.value, ast.Name) and node.value.id in ("self", "cls"):
                continue
            bad.append(f"{path.relative_to(ROOT)}:{node.lineno}: .{attr}")
    assert bad == []


@pytest.mark.parametrize("layer, forbidden", [
    ("dmf", ("dmf.cli", "experiments", "benchmarks")),
    ("benchmarks", ("experiments", "dmf.cli")),
    ("experiments", ("benchmarks", "dmf.cli")),
])
def test_layers_import_downwards(layer, forbidden):
    bad = []
    for module, (path, tree) in SOURCES.items():
        if module.split(".")[0] != layer or module.startswith("dmf.cli"):
            continue
        for target, _, line in _imports(module, tree):
            if any(target == f or target.startswith(f + ".") for f in forbidden):
                bad.append(f"{path.relative_to(ROOT)}:{line}: {target}")
    assert bad == []


# The pipeline's layers, bottom up (BUILD_NOTES.md, "Architecture"); every other dmf module is the base layer.
LAYERS = ("dmf.geometry", "dmf.model", "dmf.fields", "dmf.render", "dmf.apps", "dmf.cli")


def _layer(module: str) -> int:
    for i, prefix in enumerate(LAYERS, start=1):
        if module == prefix or module.startswith(prefix + "."):
            return i
    return 0


def test_every_module_is_in_a_layer_or_the_small_base():
    base = sorted(m for m in SOURCES if m.startswith("dmf") and _layer(m) == 0)
    assert base == ["dmf", "dmf.atomic", "dmf.chunking", "dmf.distributed", "dmf.errors", "dmf.inputs",
                    "dmf.source_options"]


def test_dmf_modules_import_only_their_own_layer_or_lower_ones():
    bad = []
    for module, (path, tree) in SOURCES.items():
        if not module.startswith("dmf"):
            continue
        for target, _, line in _imports(module, tree):
            if target.split(".")[0] == "dmf" and _layer(target) > _layer(module):
                bad.append(f"{path.relative_to(ROOT)}:{line}: {LAYERS[_layer(module) - 1] if _layer(module) else 'base'}"
                           f" imports {target}")
    assert bad == []


def test_commands_do_not_import_each_other():
    bad = []
    for module, (path, tree) in SOURCES.items():
        if not module.startswith("dmf.cli.commands."):
            continue
        for target, _, line in _imports(module, tree):
            if target.startswith("dmf.cli") and target not in (module, "dmf.cli.commands"):
                bad.append(f"{path.relative_to(ROOT)}:{line}: {target}")
    assert bad == []


def test_no_optax_anywhere():
    for module, (path, tree) in SOURCES.items():
        for target, _, line in _imports(module, tree):
            assert target.split(".")[0] != "optax", f"{path}:{line}"


def test_layers_are_ordered_as_the_pipeline():
    assert [_layer(m) for m in ("dmf.errors", "dmf.geometry.exact", "dmf.model.training.loop", "dmf.fields.grids",
                                "dmf.render.tracers", "dmf.apps.proxies", "dmf.cli.commands.render")] == list(range(7))
