"""The options that several commands share: a field source and a tracer (`dmf render`, `dmf trace`), and the
one range of `--res`.

Nothing here imports JAX: the options are registered whenever the parser is built, also for `dmf --help`,
which must stay instant. Choices that the library defines (tracer kinds, scene names, presets) are
therefore `LibraryNames`, read from their module when argparse first checks or lists them; the library's
numeric defaults are copied, each beside the name it copies, and tests/test_cli_constants.py holds every
copy equal to its original.
"""
from __future__ import annotations

import importlib
import math

from dmf.errors import DmfInputError

DEFAULT_GRID = 64  # dmf.apps.sources.DEFAULT_GRID
GRID_SUBDIVISIONS = 1  # dmf.apps.sources.GRID_SUBDIVISIONS
EPSILON = 1e-4  # dmf.render.tracers.Tracer.epsilon
MAX_ITERATIONS = 100  # dmf.render.tracers.Tracer.max_iterations
UNDERSTEP = 0.95  # dmf.render.tracers.Tracer.understep
# The tracers refuse an understep above 1 (a step longer than the field's safe distance): checked here too,
# so that the error names the flag and arrives before anything is loaded.
UNDERSTEP_MAX = 1.0
MEDIAL_CHECK = 1.0  # dmf.render.tracers.Tracer.medial_check
CHUNK = 65536
INT32_MAX = 2**31 - 1

# Pixels per side of an image (`dmf render`, `dmf ao`, `dmf demo`) and grid samples per axis (`dmf mesh`):
# with fewer than 8 across the shape, neither shows anything of it. At 16384² a render's whole-image arrays
# (about 150 bytes a pixel: 2.7 GiB peak at 4096², BUILD_NOTES "Memory bounds, measured") reach some
# 40 GiB, the most a large host holds.
RES_MIN, RES_MAX = 8, 16384
# Grid samples per axis of `dmf mesh`: marching cubes evaluates N³ points, and the mesh it gives, about N²
# triangles, is held and merged whole, so its ceiling is lower than an image's.
MESH_RES_MAX = 2048


def check_resolution(flag: str, values, maximum: int = RES_MAX) -> None:
    """Every value of `flag` (one int or several) within RES_MIN..maximum, else one line (exit 2)."""
    for value in values if isinstance(values, (list, tuple)) else (values,):
        if not RES_MIN <= value <= maximum:
            raise DmfInputError(f"{flag} must be between {RES_MIN} and {maximum}, got {value}")


class LibraryNames:
    """A tuple of names defined by a library module, imported on first use (argparse `choices`)."""

    def __init__(self, module: str, attribute: str):
        self.module = module
        self.attribute = attribute

    def names(self) -> tuple[str, ...]:
        return tuple(getattr(importlib.import_module(self.module), self.attribute))

    def __contains__(self, name) -> bool:
        return name in self.names()

    def __iter__(self):
        return iter(self.names())

    def __str__(self) -> str:
        return " ".join(self.names())


TRACER_NAMES = LibraryNames("dmf.render.tracers", "TRACERS")
SCENE_NAMES = LibraryNames("dmf.geometry.scenes", "SCENE_NAMES")
PRESET_NAMES = LibraryNames("dmf.model.training", "PRESETS")
MEDIAL_TRACERS = ("medial", "medial_backface")  # the tracers that read M
BDF_TRACERS = ("backface", "medial_backface")  # the tracers that read b


def add_source_arguments(p) -> None:
    """--model | --scene | --mesh [--grid ...], and the tracer options."""
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--model", metavar="DIR", help="trained model directory (dmf train)")
    scene = src.add_argument("--scene", metavar="NAME", help="analytic scene: %(scene_names)s")
    # Read by the help formatter only ("%(scene_names)s"): an unknown name is the loader's one-line error.
    scene.scene_names = SCENE_NAMES
    src.add_argument("--mesh", metavar="MESH", help="triangle mesh, traced as discrete SDF/BDF grids")
    p.add_argument("--grid", type=int, default=None, metavar="N",
                   help=f"grid resolution N³ for --mesh (default {DEFAULT_GRID})")
    p.add_argument("--raw-bdf", action="store_true",
                   help="--mesh: trace the raw (uncorrected, unsafe) BDF grid instead of the corrected one")
    p.add_argument("--grid-subdivisions", type=int, default=GRID_SUBDIVISIONS, metavar="K",
                   help=f"--mesh: bound each cell by K³ sub-cells in the BDF correction (default {GRID_SUBDIVISIONS})")
    p.add_argument("--tracer", required=True, choices=TRACER_NAMES, metavar="TRACER", help="one of: %(choices)s")
    p.add_argument("--max-iterations", type=int, default=MAX_ITERATIONS, metavar="K",
                   help=f"iteration cap (default {MAX_ITERATIONS})")
    p.add_argument("--epsilon", type=float, default=EPSILON, help=f"hit threshold in field units (default {EPSILON:g})")
    p.add_argument("--understep", type=float, default=UNDERSTEP,
                   help=f"medial tracer step factor in (0, {UNDERSTEP_MAX:g}] (default {UNDERSTEP})")
    add_medial_check_argument(p)
    p.add_argument("--chunk", type=int, default=CHUNK, help=f"rays per jitted chunk (default {CHUNK})")
    p.add_argument("--all-devices", action="store_true",
                   help="split each chunk's rays over all devices (GPUs, or host devices with XLA_FLAGS="
                        "--xla_force_host_platform_device_count=N); equal to one device's to float rounding")
    p.add_argument("--ao", choices=("none", "mfao"), default="none",
                   help="add an 'ao' channel/array: medial-field AO (MODEL_DIR/ao.json constants if present, "
                        "else the defaults fitted across the shared meshes)")


def add_medial_check_argument(p) -> None:
    p.add_argument("--medial-check", type=float, default=MEDIAL_CHECK, metavar="C",
                   help=f"medial tracer: keep a step only if the landing point's backward medial sphere x C plus "
                        f"the start's distance covers it (0: off; default {MEDIAL_CHECK:g})")


def check_tracer_arguments(args) -> None:
    """The tracer options' user errors (one line each, exit 2). Cheap, so commands call it before loading
    anything."""
    # The tracers count iterations in int32 (JAX's default integer): a larger cap overflows when it is traced.
    if not 1 <= args.max_iterations <= INT32_MAX:
        raise DmfInputError(f"--max-iterations must be between 1 and {INT32_MAX}, got {args.max_iterations}")
    # inf would make every pixel a hit at its first step; nan no pixel.
    if not (math.isfinite(args.epsilon) and args.epsilon > 0):
        raise DmfInputError(f"--epsilon must be finite and positive, got {args.epsilon}")
    if not 0 < args.understep <= UNDERSTEP_MAX:  # nan fails too
        raise DmfInputError(f"--understep must be in (0, {UNDERSTEP_MAX:g}], got {args.understep}")
    if not (math.isfinite(args.medial_check) and args.medial_check >= 0):
        raise DmfInputError(f"--medial-check must be finite and >= 0, got {args.medial_check}")
    if not 1 <= args.chunk <= INT32_MAX:
        raise DmfInputError(f"--chunk must be between 1 and {INT32_MAX}, got {args.chunk}")
    # A mesh is traced as SDF/BDF grids, which have no medial field: say so before the grids are built.
    if getattr(args, "mesh", None) is not None and args.tracer in MEDIAL_TRACERS:
        raise DmfInputError(f"--tracer {args.tracer} needs a medial field, and a --mesh is traced as SDF/BDF grids "
                            f"without one; train a model (`dmf train MESH`) and pass --model")
