"""Shared plumbing of the experiments: arguments, scenes, the trained-model cache, results and plots.

Every experiment is ``python -m experiments.<name> [--quick] [--scenes NAMES_OR_PATHS ...] [--out DIR]
[--models DIR]``; `main` turns a `DmfInputError` into one line on stderr and exit code 2, like the dmf CLI.

Trained models are cached under ``--models`` (default ``out/models``) as
``<sha256(mesh file)[:12]>-<preset>-<sha256(train config)[:8]>``, so a rerun (or another experiment on the
same mesh and preset) loads the model instead of training it again.

Tracing whole views (framed cameras, bounding-sphere starts, numpy renders) is `dmf.render.views`.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import pathlib
import platform
import shlex
import sys
import time
import warnings
from typing import Any, Callable, Sequence

import jax
import matplotlib
import numpy as np
from tqdm import tqdm

from dmf.atomic import atomic_path, save_json, save_text
from dmf.errors import DmfInputError
from dmf.geometry import shared_dir
from dmf.geometry.shape2d import write_disk_png

# The trained-model cache lives in the library so that the benchmarks share it; re-exported for the experiments.
from dmf.model.training.cache import TrainedModel, config_hash, file_sha256, model_key, trained_model  # noqa: F401

SHARED = shared_dir()
MESHES = SHARED / "meshes"
SHAPES2D = SHARED / "shapes2d"

# Built-in stand-ins (trimesh.creation) for quick mode when ../shared is absent.
BUILTIN_MESHES = ("torus", "capsule", "icosphere")

# Quick mode (CI's check that every experiment runs end to end) trains the quick preset's network and losses
# for 100 ArmijoSGD steps with no LBFGS and the volume sampling of before issue 12, instead of the preset's
# 600 LBFGS iterations: seconds, not a minute, per shape. Its numbers say nothing of the preset.
QUICK_OVERRIDES = {"steps": 100, "lbfgs_steps": 0, "noise_sigmas": (0.01, 0.05), "uniform_fraction": 0.2}


def quick_overrides(args) -> dict | None:
    """The train-config overrides of quick mode (None in the default mode: the preset as it is)."""
    return dict(QUICK_OVERRIDES) if args.quick else None


def say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# ---- arguments and the entry point ---------------------------------------------------------------------

def experiment_parser(name: str, description: str | None) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=f"python -m experiments.{name}", description=description,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="tiny settings (CI): < 2 minutes on 2 cores")
    p.add_argument("--scenes", nargs="+", default=None, metavar="NAME_OR_PATH",
                   help="scene names or mesh/PNG paths (default: the paper's scenes)")
    p.add_argument("--out", default=None, help=f"output directory (default out/experiments/{name})")
    p.add_argument("--models", default=None, help="trained-model cache (default out/models)")
    p.add_argument("--seed", type=int, default=0)
    return p


def main(name: str, parser: argparse.ArgumentParser, run: Callable[[argparse.Namespace], int],
         argv: Sequence[str] | None = None) -> int:
    warnings.filterwarnings("ignore", message=".*JAXopt is no longer maintained.*", category=DeprecationWarning)
    args = parser.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    args.out = pathlib.Path(args.out or f"out/experiments/{name}{'_quick' if args.quick else ''}")
    args.models = pathlib.Path(args.models or "out/models")
    if args.out.exists() and not args.out.is_dir():
        print(f"experiments.{name}: error: --out must be a directory, got the file {args.out}", file=sys.stderr)
        return 2
    try:
        return int(run(args) or 0)
    except DmfInputError as e:
        print(f"experiments.{name}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"experiments.{name}: interrupted", file=sys.stderr)
        return 130


# ---- scenes --------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class SceneSpec:
    name: str  # the row label
    path: pathlib.Path | None  # mesh or PNG; None for analytic scenes
    note: str = ""  # e.g. "mecha: mechanical1_20k.ply"


def builtin_mesh(name: str, directory: pathlib.Path) -> pathlib.Path:
    """A trimesh.creation shape written (atomically) as PLY, so that it has a file hash like any mesh."""
    import trimesh  # deferred: ~0.7 s to import, and only quick mode without ../shared needs it

    makers = {"torus": lambda: trimesh.creation.torus(major_radius=1.0, minor_radius=0.35, major_sections=48,
                                                       minor_sections=24),
              "capsule": lambda: trimesh.creation.capsule(height=1.2, radius=0.4, count=[24, 24]),
              "icosphere": lambda: trimesh.creation.icosphere(subdivisions=3, radius=1.0)}
    if name not in makers:
        raise DmfInputError(f"unknown built-in mesh {name!r} (expected {', '.join(BUILTIN_MESHES)})")
    path = pathlib.Path(directory) / f"builtin_{name}.ply"
    if not path.is_file():
        with atomic_path(path, suffix=".ply") as tmp:
            makers[name]().export(str(tmp))
    return path


def builtin_disk(directory: pathlib.Path) -> pathlib.Path:
    """A disk silhouette written as PNG, the 2D experiments' stand-in when ../shared is absent."""
    path = pathlib.Path(directory) / "builtin_disk.png"
    if not path.is_file():
        write_disk_png(path, size=96)
    return path


def resolve_scenes(entries: Sequence[str] | None, known: dict[str, str], default: Sequence[str], *,
                   quick_fallback: Sequence[str] = (), builtin_dir: pathlib.Path | None = None,
                   base: pathlib.Path | None = None, suffixes=(".ply", ".obj", ".off", ".stl"),
                   analytic: Sequence[str] = (),
                   fallback: Callable[[], list[SceneSpec]] | None = None) -> list[SceneSpec]:
    """Scene names (keys of `known`: file names under `base`, default ../shared/meshes; or `analytic` names)
    or paths → SceneSpecs.

    A known scene whose file is missing (../shared absent) is skipped with a message; if nothing is left,
    the `quick_fallback` built-in meshes are used (quick mode), or `fallback()`'s scenes, or the run stops
    with one line. A bad entry (neither a known name nor an existing file of the right kind) is a
    `DmfInputError`."""
    base = MESHES if base is None else base
    names = list(default) if entries is None else list(entries)
    specs: list[SceneSpec] = []
    skipped: list[str] = []
    for entry in names:
        key = entry.lower()
        if key in analytic:
            specs.append(SceneSpec(key, None))
        elif key in known:
            path = base / known[key]
            if path.is_file():
                note = "" if pathlib.Path(known[key]).stem.split("_")[0] == key else f"{key}: {known[key]}"
                specs.append(SceneSpec(key, path, note))
            else:
                skipped.append(f"{key} ({path} not found)")
        elif builtin_dir is not None and (key.startswith("builtin:") or key in BUILTIN_MESHES):
            specs.append(SceneSpec(key.split(":")[-1], builtin_mesh(key.split(":")[-1], builtin_dir)))
        else:
            p = pathlib.Path(entry)
            if not p.is_file():
                raise DmfInputError(f"--scenes: {entry!r} is neither a known scene ({', '.join(list(analytic) + list(known))}) "
                                    f"nor an existing file")
            if p.suffix.lower() not in suffixes:
                raise DmfInputError(f"--scenes: {entry} must be one of {', '.join(suffixes)}")
            specs.append(SceneSpec(p.stem, p))
    for s in skipped:
        say(f"skipping scene {s}")
    if not specs and quick_fallback and builtin_dir is not None:
        say(f"no shared scene available; using built-in {', '.join(quick_fallback)}")
        specs = [SceneSpec(n, builtin_mesh(n, builtin_dir)) for n in quick_fallback]
    if not specs and fallback is not None:
        specs = fallback()
    if not specs:
        raise DmfInputError(f"no scene to run (skipped: {'; '.join(skipped) or 'none given'})")
    return specs


# ---- results -------------------------------------------------------------------------------------------

def machine() -> dict:
    try:
        load = [round(v, 2) for v in os.getloadavg()]
    except OSError:
        load = None
    return {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(), "load_average": load, "python": platform.python_version(),
            "jax": jax.__version__, "devices": [str(d) for d in jax.devices()],
            "date": time.strftime("%Y-%m-%d %H:%M:%S %Z")}


def fmt(v, digits: int = 2) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "–"
    if isinstance(v, (int, np.integer)):
        return str(v)
    return f"{v:.{digits}f}"


def md_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def command_line(name: str, args) -> str:
    """The command as given (`main` keeps its argv), with the --out it resolved to."""
    argv = getattr(args, "argv", None)
    if argv is not None:
        given = "--out" in argv or any(a.startswith("--out=") for a in argv)
        return shlex.join(["python", "-m", f"experiments.{name}", *argv] + ([] if given else ["--out", str(args.out)]))
    parts = [f"python -m experiments.{name}"]
    if args.quick:
        parts.append("--quick")
    if args.scenes:
        parts += ["--scenes"] + list(args.scenes)
    parts += ["--out", str(args.out)]
    return " ".join(parts)


def write_results(out: pathlib.Path, name: str, args, results: dict, markdown: str, wall_s: float) -> None:
    """DIR/results.json (with the command, mode, machine and wall time) and DIR/results.md."""
    meta = {"experiment": name, "command": command_line(name, args), "mode": "quick" if args.quick else "default",
            "wall_s": round(wall_s, 2), "machine": machine()}
    save_json(out / "results.json", {**results, "meta": meta})
    m = meta["machine"]
    header = (f"# {name}\n\nCommand: `{meta['command']}` ({meta['mode']} mode), {wall_s:.0f} s on "
              f"{m['cpus']} CPU cores ({m['processor']}, load average {m['load_average']}), jax {m['jax']}, "
              f"{m['date']}.\n\n")
    save_text(out / "results.md", header + markdown)


def save_figure(fig, path) -> None:
    plt = pyplot()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def pyplot():
    """matplotlib.pyplot on the Agg backend."""
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # deferred: the backend must be chosen before pyplot's first import

    return plt


def progress(iterable, desc: str, total: int | None = None):
    return tqdm(iterable, desc=desc, total=total, file=sys.stderr, leave=False, dynamic_ncols=True)
