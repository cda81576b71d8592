"""Shared plumbing of the experiments: arguments, scenes, the trained-model cache, tracing, results and plots.

Every experiment is ``python -m experiments.<name> [--quick] [--scenes NAMES_OR_PATHS ...] [--out DIR]
[--models DIR]``; `main` turns a `DmfInputError` into one line on stderr and exit code 2, like the dmf CLI.

Trained models are cached under ``--models`` (default ``out/models``) as
``<sha256(mesh file)[:12]>-<preset>-<sha256(train config)[:8]>``, so a rerun (or another experiment on the
same mesh and preset) loads the model instead of training it again.
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import pathlib
import platform
import sys
import time
import warnings
from typing import Any, Callable, Sequence

import numpy as np

from dmf.errors import DmfInputError

REPO = pathlib.Path(__file__).resolve().parents[1]
SHARED = pathlib.Path(os.environ.get("DMF_SHARED", REPO.parent / "shared"))
MESHES = SHARED / "meshes"
SHAPES2D = SHARED / "shapes2d"

# Built-in stand-ins (trimesh.creation) for quick mode when ../shared is absent.
BUILTIN_MESHES = ("torus", "capsule", "icosphere")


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
    import trimesh

    from dmf.atomic import atomic_path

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


def resolve_scenes(entries: Sequence[str] | None, known: dict[str, str], default: Sequence[str], *,
                   quick_fallback: Sequence[str] = (), builtin_dir: pathlib.Path | None = None,
                   base: pathlib.Path | None = None, suffixes=(".ply", ".obj", ".off", ".stl"),
                   analytic: Sequence[str] = ()) -> list[SceneSpec]:
    """Scene names (keys of `known`: file names under `base`, or `analytic` names) or paths → SceneSpecs.

    A known scene whose file is missing (../shared absent) is skipped with a message; if nothing is left,
    the `quick_fallback` built-in meshes are used (quick mode) or the run stops with one line. A bad entry
    (neither a known name nor an existing file of the right kind) is a `DmfInputError`."""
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
        elif key.startswith("builtin:") or (key in BUILTIN_MESHES and builtin_dir is not None):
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
    if not specs:
        raise DmfInputError(f"no scene to run (skipped: {'; '.join(skipped) or 'none given'})")
    return specs


# ---- the trained-model cache ---------------------------------------------------------------------------

def file_sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def config_hash(config_dict: dict) -> str:
    return hashlib.sha256(json.dumps(config_dict, sort_keys=True, default=str).encode()).hexdigest()


@dataclasses.dataclass
class TrainedModel:
    params: Any
    config: dict
    directory: pathlib.Path
    cached: bool
    train_seconds: float | None  # wall time of the training that made it (from its metrics.json)


def model_key(source, preset: str, config, seed: int) -> str:
    return f"{file_sha256(source)[:12]}-{preset}-{config_hash({'train': config.as_dict(), 'seed': seed})[:8]}"


def trained_model(geometry, source, preset: str, models: pathlib.Path, seed: int = 0,
                  overrides: dict | None = None, show_progress: bool = True) -> TrainedModel:
    """The model of `source` (a mesh or PNG file) for the preset (+ overrides), trained once and cached."""
    from dmf import atomic, model_io, network, train

    config = train.preset(preset, geometry.dim)
    if overrides:
        config = dataclasses.replace(config, **overrides)
    directory = pathlib.Path(models) / model_key(source, preset, config, seed)
    if (directory / model_io.PARAMS).is_file() and (directory / model_io.CONFIG).is_file():
        params, config_dict = model_io.load_model(directory)
        seconds = None
        if (directory / "metrics.json").is_file():
            seconds = json.loads((directory / "metrics.json").read_text()).get("wall_s")
        say(f"using the cached model {directory}")
        return TrainedModel(params, config_dict, directory, True, seconds)
    say(f"training {preset} preset on {source} -> {directory}")
    directory.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    pools = train.build_pools(geometry, config, seed)
    result = train.train(geometry, config, seed=seed, checkpoint_path=directory / "checkpoint.npz",
                         show_progress=show_progress, pools=pools)
    config_dict = {
        "network": network.config_from_params(result.params).as_dict(),
        "preset": preset,
        "source": str(pathlib.Path(source).resolve()),
        "source_sha256": file_sha256(source),
        "kind": "mesh" if geometry.dim == 3 else "silhouette",
        "dim": geometry.dim,
        "normalization": geometry.normalization.as_dict(),
        "seed": seed,
        "train": config.as_dict(),
    }
    train.write_log(directory / "train_log.csv", result.log)
    wall = time.perf_counter() - t0
    atomic.save_json(directory / "metrics.json", {"steps": config.steps + config.lbfgs_steps,
                                                  "param_count": network.param_count(result.params),
                                                  "wall_s": round(wall, 3), "pool_s": round(result.pool_seconds, 3),
                                                  "final": result.log[-1] if result.log else {}})
    # Written last: a model directory counts as cached only once params.npz and config.json exist.
    model_io.save_model(directory, result.params, config_dict)
    return TrainedModel(result.params, config_dict, directory, False, wall)


# ---- tracing helpers -----------------------------------------------------------------------------------

def framed_views(bounds, n: int, width: int, elevation: float = 20.0, fov: float = 40.0, margin: float = 1.1):
    """n orbit cameras evenly spaced in azimuth around the bounds, at the distance that frames them."""
    from dmf.camera import framing_distance, orbit

    centre, distance = framing_distance(bounds, fov, margin)
    cams = [orbit(360.0 * i / n + 30.0, elevation, distance, target=tuple(centre.tolist()), fov_degrees=fov,
                  width=width, height=width) for i in range(n)]
    return cams, centre, distance


def bounding_sphere_start(origins: np.ndarray, directions: np.ndarray, centre, radius: float):
    """Move ray origins forward to where they enter the bounding sphere; (origins, entered, t_offset).

    Tracing from the bounding sphere (as renderers do with a bounding volume) keeps the iteration counts
    about the shape rather than the camera distance; rays that miss the sphere need no field evaluation."""
    oc = origins - np.asarray(centre, np.float64)[None]
    b = np.sum(oc * directions, axis=1)
    c = np.sum(oc * oc, axis=1) - radius * radius
    disc = b * b - c
    entered = disc > 0
    t0 = np.maximum(-b - np.sqrt(np.maximum(disc, 0.0)), 0.0)
    return origins + t0[:, None] * directions, entered, t0


_RENDER_CACHE: dict = {}


def render_rays_np(field, params, origins: np.ndarray, directions: np.ndarray, tracer, light=None,
                   shadows: bool = False) -> dict[str, np.ndarray]:
    """`dmf.render.render_rays`, jitted once per (field, tracer, shadows, shape), with numpy in and out."""
    import jax
    import jax.numpy as jnp

    from dmf.render import render_rays

    fn = _RENDER_CACHE.get("fn")
    if fn is None:
        fn = _RENDER_CACHE["fn"] = jax.jit(render_rays, static_argnames=("shadows", "chunk_size"))
    light = jnp.asarray([0.0, 1.0, 0.0] if light is None else light, jnp.float32)
    out = fn(field, params, jnp.asarray(origins, jnp.float32), jnp.asarray(directions, jnp.float32), tracer,
             light, shadows=shadows, chunk_size=min(16384, len(origins)))
    return {k: np.asarray(v) for k, v in jax.device_get(out).items()}


def images_of(out: dict[str, np.ndarray], camera) -> dict[str, np.ndarray]:
    """Per-ray outputs → (H, W) images with rgb and alpha, as `dmf.render.render` gives them."""
    from dmf.render import ALBEDO

    h, w = camera.height, camera.width
    images = {k: v.reshape((h, w) + v.shape[1:]) for k, v in out.items()}
    images["rgb"] = images["shading"][..., None] * np.asarray(ALBEDO, np.float32)
    images["alpha"] = images["hit"].astype(np.float32)
    return images


# ---- results -------------------------------------------------------------------------------------------

def machine() -> dict:
    import jax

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
    parts = [f"python -m experiments.{name}"]
    if args.quick:
        parts.append("--quick")
    if args.scenes:
        parts += ["--scenes"] + list(args.scenes)
    parts += ["--out", str(args.out)]
    return " ".join(parts)


def write_results(out: pathlib.Path, name: str, args, results: dict, markdown: str, wall_s: float) -> None:
    """DIR/results.json (with the command, mode, machine and wall time) and DIR/results.md."""
    from dmf.atomic import save_json, save_text

    meta = {"experiment": name, "command": command_line(name, args), "mode": "quick" if args.quick else "default",
            "wall_s": round(wall_s, 2), "machine": machine()}
    save_json(out / "results.json", {**results, "meta": meta})
    m = meta["machine"]
    header = (f"# {name}\n\nCommand: `{meta['command']}` ({meta['mode']} mode), {wall_s:.0f} s on "
              f"{m['cpus']} CPU cores ({m['processor']}, load average {m['load_average']}), jax {m['jax']}, "
              f"{m['date']}.\n\n")
    save_text(out / "results.md", header + markdown)


def save_figure(fig, path) -> None:
    import matplotlib.pyplot as plt

    from dmf.atomic import atomic_path

    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def progress(iterable, desc: str, total: int | None = None):
    from tqdm import tqdm

    return tqdm(iterable, desc=desc, total=total, file=sys.stderr, leave=False, dynamic_ncols=True)
