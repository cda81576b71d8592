"""The CLI's copies of library constants equal their originals, and the shared option bounds hold.

`dmf --help` imports no JAX, so dmf/cli/ copies the library's names and defaults that its help and argparse
defaults need, each beside a comment naming the original (`X = 1  # dmf.module.NAME`, or
`# dmf.module.function(param)` for a parameter's default). Every such comment is found and checked here,
so that a changed library default fails this file instead of leaving `dmf --help` wrong."""
import ast
import importlib
import inspect
import io
import pathlib
import re
import tokenize

import numpy as np
import pytest

from dmf.cli import main, options
from dmf.errors import DmfInputError

CLI = pathlib.Path(__file__).resolve().parents[1] / "dmf" / "cli"
REFERENCE = re.compile(r"#\s*(dmf(?:\.\w+)+)(?:\((\w+)\))?")


def _resolve(dotted: str, parameter: str | None):
    parts = dotted.split(".")
    for k in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:k]))
        except ModuleNotFoundError:
            continue
        for name in parts[k:]:
            obj = getattr(obj, name)
        return inspect.signature(obj).parameters[parameter].default if parameter else obj
    raise ModuleNotFoundError(dotted)


def _copies():
    """(cli module, constant, library reference, parameter or None) for each module-level constant of dmf/cli
    whose line carries a `# dmf....` comment."""
    out = []
    for path in sorted(CLI.rglob("*.py")):
        source = path.read_text()
        comments = {tok.start[0]: tok.string for tok in tokenize.generate_tokens(io.StringIO(source).readline)
                    if tok.type == tokenize.COMMENT}
        module = ".".join(path.relative_to(CLI.parents[1]).with_suffix("").parts)
        for node in ast.parse(source).body:
            if isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name):
                m = REFERENCE.match(comments.get(node.lineno, ""))
                if m:
                    out.append((module, node.targets[0].id, m[1], m[2]))
    return out


COPIES = _copies()


def test_the_copies_are_found():
    """A scan that found nothing would pass every check below."""
    found = {f"{module.rsplit('.', 1)[-1]}.{name}" for module, name, _, _ in COPIES}
    assert {"options.DEFAULT_GRID", "options.GRID_SUBDIVISIONS", "options.EPSILON", "options.MAX_ITERATIONS",
            "options.UNDERSTEP", "train.DEFAULT_BDF_WEIGHT", "mesh.DEFAULT_SLAB", "proxies.SEPARATION_EPSILON",
            "proxies.SEPARATIONS", "proxies.SEPARATION", "evaluate.POINTS", "evaluate.SEED",
            "evaluate.CHAMFER_RESOLUTION"} <= found


@pytest.mark.parametrize("module, name, reference, parameter", COPIES,
                         ids=[f"{m.rsplit('.', 1)[-1]}.{n}" for m, n, _, _ in COPIES])
def test_a_cli_copy_equals_the_library_constant(module, name, reference, parameter):
    assert getattr(importlib.import_module(module), name) == _resolve(reference, parameter)


def test_the_choices_read_from_the_library_are_its_own():
    from dmf.geometry import scenes
    from dmf.model import training
    from dmf.render.tracers import TRACERS

    assert tuple(options.TRACER_NAMES) == TRACERS and "medial" in options.TRACER_NAMES
    assert tuple(options.SCENE_NAMES) == scenes.SCENE_NAMES
    assert tuple(options.PRESET_NAMES) == training.PRESETS
    assert str(options.SCENE_NAMES) == " ".join(scenes.SCENE_NAMES)
    assert set(options.MEDIAL_TRACERS) | set(options.BDF_TRACERS) <= set(TRACERS)


def test_the_tracer_option_bounds_are_the_tracers():
    from dmf.render.tracers import Tracer

    Tracer("medial", understep=options.UNDERSTEP_MAX)
    with pytest.raises(DmfInputError):
        Tracer("medial", understep=float(np.nextafter(options.UNDERSTEP_MAX, 2.0)))
    assert options.INT32_MAX == np.iinfo(np.int32).max


def test_the_preset_help_gives_each_presets_size_and_steps():
    import jax

    from dmf.cli.commands.train import PRESETS_HELP
    from dmf.model import network, training

    blocks = re.split(r"\n  (?=\w+ {2,})", PRESETS_HELP)
    for name in training.PRESETS:
        (block,) = [b for b in blocks if b.startswith(f"{name} ")]
        config = training.preset(name)
        # eval_shape: the count needs the shapes only, not the paper net's 445k initialised weights.
        count = network.param_count(jax.eval_shape(lambda k: network.init(k, config.network), jax.random.PRNGKey(0)))
        assert f"{count:,} params" in block, name
        for n in (config.steps, config.lbfgs_steps):
            assert not n or re.search(rf"\b{n}\b", block), (name, n)
        if config.time_budget_s is not None:
            assert f"{config.time_budget_s:g} s" in block, name


def test_the_train_help_names_the_trainable_scenes():
    from dmf.cli.commands.train import PRESETS_HELP
    from dmf.geometry.scenes import TRAINABLE_SCENE_NAMES

    assert f"scenes that can be trained: {' '.join(TRAINABLE_SCENE_NAMES)} (" in PRESETS_HELP


def test_the_release_constants_in_dmf_ao_help_are_the_librarys():
    from dmf.apps.ambient_occlusion import RELEASE_CONSTANTS as r
    from dmf.cli.commands import ao

    assert f"a = {r.a:g}, p = {r.p:g}, ε = {r.epsilon:g}" in ao.__doc__


def test_every_library_name_the_cli_cites_exists():
    cited = set()
    for path in CLI.rglob("*.py"):
        for m in re.finditer(r"(?<![\w.])(dmf(?:\.[A-Za-z_]\w*)+)", path.read_text()):
            if not m[1].startswith("dmf.cli"):
                cited.add(m[1])
    assert "dmf.apps.ambient_occlusion.DEFAULT_CONSTANTS" in cited
    missing = []
    for name in sorted(cited):
        try:
            _resolve(name, None)
        except (AttributeError, ModuleNotFoundError):
            missing.append(name)
    assert missing == []


# ---- the one resolution range ------------------------------------------------------------------------------

def test_the_resolution_range_is_checked_at_both_ends():
    for maximum in (options.RES_MAX, options.MESH_RES_MAX):
        options.check_resolution("--res", [options.RES_MIN, maximum], maximum)
        for bad in (options.RES_MIN - 1, maximum + 1):
            message = f"--res must be between {options.RES_MIN} and {maximum}, got {bad}"
            with pytest.raises(DmfInputError, match=message):
                options.check_resolution("--res", bad, maximum)
    assert options.MESH_RES_MAX < options.RES_MAX


@pytest.mark.parametrize("argv, flag, maximum", [
    (["render", "--scene", "sphere", "--tracer", "sphere", "--res", "7"], "--res", options.RES_MAX),
    (["render", "--scene", "sphere", "--tracer", "sphere", "--res", "64", str(options.RES_MAX + 1)], "--res",
     options.RES_MAX),
    (["ao", "MODEL", "--mesh", "m.ply", "--res", str(options.RES_MAX + 1)], "--res", options.RES_MAX),
    (["mesh", "MODEL", "--res", str(options.MESH_RES_MAX + 1)], "--res", options.MESH_RES_MAX),
    (["demo", "--res", "7"], "--res", options.RES_MAX),
    (["demo", "--render-res", str(options.RES_MAX + 1)], "--render-res", options.RES_MAX),
])
def test_every_command_refuses_a_resolution_out_of_range_in_one_line(tmp_path, capsys, argv, flag, maximum):
    out = tmp_path / {"render": "a.exr", "ao": "ao", "mesh": "m.ply", "demo": "demo"}[argv[0]]
    assert main([*argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"dmf: error: {flag} must be between {options.RES_MIN} and {maximum}")
    assert list(tmp_path.iterdir()) == []


def test_an_understep_out_of_range_names_the_flag_and_the_value(tmp_path, capsys):
    assert main(["render", "--scene", "sphere", "--tracer", "medial", "--understep", "2", "--res", "8",
                 "--out", str(tmp_path / "a.exr")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--understep" in err[0] and "got 2" in err[0]
