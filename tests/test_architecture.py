"""The dependency rule, checked from the source: no import cycle, no reach into another module's private
names, layers that only import downwards (BUILD_NOTES.md, "Architecture"); argparse only in dmf.cli, no
module over MAX_LINES lines, and documents that cite only what is in the repository."""
import ast
import glob
import pathlib
import re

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
    assert base == ["dmf", "dmf.atomic", "dmf.chunking", "dmf.distributed", "dmf.errors", "dmf.inputs"]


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
    """What commands share lives in dmf.cli's option modules (dmf/cli/options.py, ...), never in a command, and
    no command imports the dispatcher that imports them all."""
    bad = []
    for module, (path, tree) in SOURCES.items():
        if not module.startswith("dmf.cli.commands."):
            continue
        for target, _, line in _imports(module, tree):
            if (target.startswith("dmf.cli.commands.") and target != module) or target == "dmf.cli":
                bad.append(f"{path.relative_to(ROOT)}:{line}: {target}")
    assert bad == []


def test_argparse_only_in_the_cli():
    """The library takes typed parameters; flags, parsers and checks of a parsed Namespace are dmf.cli's.
    (experiments/ and benchmarks/ are entry points of their own, with their own flags.)"""
    bad = []
    for module, (path, tree) in SOURCES.items():
        if not module.startswith("dmf") or module.startswith("dmf.cli"):
            continue
        for target, _, line in _imports(module, tree):
            if target.split(".")[0] == "argparse":
                bad.append(f"{path.relative_to(ROOT)}:{line}: imports argparse")
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and node.attr in ("add_argument", "add_argument_group",
                                                                 "add_mutually_exclusive_group", "add_parser"):
                bad.append(f"{path.relative_to(ROOT)}:{node.lineno}: .{node.attr}")
    assert bad == []


def test_no_optax_anywhere():
    for module, (path, tree) in SOURCES.items():
        for target, _, line in _imports(module, tree):
            assert target.split(".")[0] != "optax", f"{path}:{line}"


def test_layers_are_ordered_as_the_pipeline():
    assert [_layer(m) for m in ("dmf.errors", "dmf.geometry.exact", "dmf.model.training.loop", "dmf.fields.grids",
                                "dmf.render.tracers", "dmf.apps.proxies", "dmf.cli.commands.render")] == list(range(7))


MAX_LINES = 600  # a module past this does more than one thing: split it


def test_no_module_is_over_the_line_limit():
    long = [f"{path.relative_to(ROOT)}: {n} lines" for path, _ in SOURCES.values()
            if (n := len(path.read_text().splitlines())) > MAX_LINES]
    assert long == []


# ---- the documents cite only what is in the repository ----------------------------------------------------

DOCUMENTS = [ROOT / "README.md", ROOT / "BUILD_NOTES.md", *sorted((ROOT / "docs").glob("*.md"))]
FENCE = re.compile(r"^\s*```")
# A path-like word of a code span: a file, a glob, a {a,b} choice, `file.py:12` or `file.py::test`.
PATH_WORD = re.compile(r"[\w./*{},:-]+")
REPO_DIRS = ("dmf", "tests", "benchmarks", "experiments", "docs")
MODULE_NAME = re.compile(r"(?<![\w/.])((?:dmf|tests|benchmarks|experiments)(?:\.\w+)+)")
# An abbreviated commit hash: hex with a letter and a digit (so neither a count nor a word).
COMMIT = re.compile(r"\b(?=[0-9a-f]*[a-f])(?=[0-9a-f]*\d)[0-9a-f]{7,40}\b")


def _code(text: str):
    """(line, text) of each code span (`...`, also one broken over lines) and of each line of a fenced block."""
    out, para, fenced = [], [], False

    def flush():
        body = "\n".join(t for _, t in para)
        for m in re.finditer(r"(`+)(.+?)\1", body, re.S):
            out.append((para[0][0] + body[:m.start()].count("\n"), m.group(2)))
        para.clear()
    for i, line in enumerate(text.splitlines(), 1):
        if FENCE.match(line):
            flush()
            fenced = not fenced
        elif fenced:
            out.append((i, line))
        elif line.strip():
            para.append((i, line))
        else:
            flush()
    flush()
    return out


REPO_FILES = sorted(str(p.relative_to(ROOT)) for d in REPO_DIRS for p in (ROOT / d).rglob("*") if p.is_file())


def _as_module(word: str) -> str:
    """benchmarks/x.py and benchmarks.x are one citation."""
    return word.removesuffix(".py").replace("/", ".")


def _removed(documents) -> set[str]:
    """What a document names on a line with a commit hash (a table row `| benchmarks.x | 63c8cc7 | ...`, or
    `git show 63c8cc7:benchmarks/x.py`): a file removed from the tree, with where to read it, may still be
    named."""
    out = set()
    for doc in documents:
        for line in doc.read_text().splitlines():
            if COMMIT.search(line):
                out |= {_as_module(m[1]) for m in MODULE_NAME.finditer(line)}
                out |= {_as_module(w.split(":")[-1]) for w in PATH_WORD.findall(line)
                        if w.split(":")[-1].split("/")[0] in REPO_DIRS and "/" in w}
    return out


REMOVED = _removed(DOCUMENTS)


def _in_repo(word: str) -> bool:
    word = re.sub(r"(::\w+|:\d+(-\d+)?)$", "", word)
    choice = re.fullmatch(r"(.*)\{([^}]*)\}(.*)", word)
    if choice:
        return all(_in_repo(choice[1] + c + choice[3]) for c in choice[2].split(","))
    return bool(glob.glob(str(ROOT / word))) or _as_module(word) in REMOVED


def _module_file(parts: list[str]) -> pathlib.Path | None:
    p = ROOT.joinpath(*parts)
    for f in (p.with_suffix(".py"), p / "__init__.py"):
        if f.is_file():
            return f
    return None


def _bad_citations(doc: pathlib.Path, text: str) -> list[str]:
    where = doc.relative_to(ROOT)
    bad = [f"{where}:{i}: {what}" for i, line in enumerate(text.splitlines(), 1)
           for what in ("/tmp/", "shared/reference") if what in line]
    for line, span in _code(text):
        for word in PATH_WORD.findall(span):
            word = word.rstrip(".,:;")
            if re.match(r"[\w.-]+:", word):
                continue  # COMMIT:path, a file of an older commit (`git show`)
            if word.split("/")[0] in REPO_DIRS and "/" in word:
                if not _in_repo(word):
                    bad.append(f"{where}:{line}: {word}")
            elif word.endswith(".py") and not word.startswith(("/", "..")):
                # A bare or partial name (`loop.py`, `training/solvers.py`): the end of some file's path.
                if not any(f == word or f.endswith("/" + word) for f in REPO_FILES):
                    bad.append(f"{where}:{line}: {word}")
        # Dotted names of our modules (`python -m benchmarks.x`, `dmf.render.tracers.Tracer`): the longest
        # prefix that is a module must exist, and the next part must at least be a word of its source.
        for m in MODULE_NAME.finditer(span):
            parts = m[1].split(".")
            k = len(parts)
            while k and _module_file(parts[:k]) is None:
                k -= 1
            if any(".".join(parts[:j]) in REMOVED for j in range(k + 1, len(parts) + 1)):
                continue
            if k == 0 or (k < len(parts) and not re.search(rf"\b{parts[k]}\b", _module_file(parts[:k]).read_text())):
                bad.append(f"{where}:{line}: {m[1]}")
    return bad


@pytest.mark.parametrize("doc", DOCUMENTS, ids=lambda d: str(d.relative_to(ROOT)))
def test_documents_cite_only_files_in_the_repository(doc):
    """No /tmp/ path, no ../shared/reference file, and every repository path or module named in code exists
    (../shared/meshes is the data, named as such), or is a removed one whose last commit a document gives."""
    assert _bad_citations(doc, doc.read_text()) == []


def test_the_citation_check_finds_what_it_should():
    text = ("`dmf/render/tracers.py:12`, `tests/test_architecture.py::test_no_import_cycle`,\n"
            "`experiments/{mfao,bdf_table}.py`, `../shared/meshes/spot.ply`, `python -m benchmarks.tracer_throughput`,\n"
            "`git show COMMIT:benchmarks/gone.py`\n\n```\npython -m dmf.cli render\n```\n")
    assert _bad_citations(ROOT / "README.md", text) == []
    wrong = ("`dmf/nowhere.py`, `loop2.py`, `experiments/{mfao,nothing}.py`, and /tmp/probe.py\n"
             "`../shared/reference/renderer.cu`, `dmf.render.tracers.no_such_name`\n\n"
             "```\npython -m benchmarks.gone\n```\n")
    assert len(_bad_citations(ROOT / "README.md", wrong)) == 7
    assert _removed([]) == set() and COMMIT.search("| `benchmarks.x` | 63c8cc7 |") and not COMMIT.search("1234567")
