"""`dmf train SOURCE SOURCE ... --out DIR` (or `--list FILE`): several shapes trained together.

One program trains them all (`dmf.model.training.shapes`: stacked params, one vmapped step, the shape axis
sharded over every device). Each shape gets DIR/<stem>/ (DIR/<stem>-2/ and so on where stems repeat) in the
format of a single-shape run, usable by every other command. A source that cannot be loaded is reported in
one line and skipped; the others train. The group's checkpoint is DIR/group-checkpoint.npz: rerunning the
same command resumes every shape from it, and the sample pools are cached under DIR/.pools by the source's
hash, so a resumed group does not rebuild them.
"""
from __future__ import annotations

import pathlib
import sys
import time

from dmf.cli.commands.train import AO_FILE, _remaining, calibrate_ao, check_out, config_of, run_in_out
from dmf.errors import DmfInputError

POOL_CACHE = ".pools"


def sources_of(args) -> list[str]:
    """The command's sources: its arguments, then --list's lines (relative paths there are relative to the
    list's folder when a file is found there)."""
    sources = [args.source] if isinstance(args.source, str) else list(args.source or [])
    if getattr(args, "list", None) is not None:
        path = pathlib.Path(args.list)
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as e:
            raise DmfInputError(f"--list {args.list}: cannot read it ({getattr(e, 'strerror', None) or e})") from None
        for line in text.splitlines():
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            beside = path.parent / line
            sources.append(str(beside) if not pathlib.Path(line).is_absolute() and beside.exists() else line)
        if not sources:
            raise DmfInputError(f"--list {args.list} names no source (one path or scene name per line)")
    if not sources:
        raise DmfInputError("no source given: name a mesh, a PNG silhouette or a scene (or --list FILE)")
    return sources


def shape_names(sources) -> list[str]:
    """A directory name per source: its stem, with -2, -3, ... where stems repeat."""
    names, seen = [], {}
    for src in sources:
        stem = pathlib.Path(str(src)).stem or "shape"
        seen[stem] = seen.get(stem, 0) + 1
        names.append(stem if seen[stem] == 1 else f"{stem}-{seen[stem]}")
    # A later stem may equal an earlier suffixed name ("a", "a", "a-2"): suffix until unique.
    taken: set[str] = set()
    for i, n in enumerate(names):
        base, j = n, 2
        while names[i] in taken:
            names[i] = f"{base}-{j}"
            j += 1
        taken.add(names[i])
    return names


def run_group(args, sources: list[str]) -> int:
    from dmf.geometry import load_geometry
    from dmf.model import training
    from dmf.model.training import shapes

    if args.out is None:
        raise DmfInputError("several sources need --out DIR (each shape's model goes to DIR/<stem>/)")
    if getattr(args, "data_parallel", False):
        raise DmfInputError("--data-parallel trains one source on all devices; a group shards its shapes over "
                            "them already")
    out = pathlib.Path(args.out)
    check_out(out)
    geometries, kept = [], []
    for src in sources:
        try:
            geometry = load_geometry(src)
        except DmfInputError as e:
            print(f"dmf train: skipping {src}: {e}", file=sys.stderr)
            continue
        if geometries and geometry.dim != geometries[0].dim:
            print(f"dmf train: skipping {src}: a {geometry.dim}D source in a group of {geometries[0].dim}D ones",
                  file=sys.stderr)
            continue
        geometries.append(geometry)
        kept.append(src)
    if not geometries:
        raise DmfInputError(f"none of the {len(sources)} sources could be loaded; nothing trained")
    config, total = config_of(args, geometries[0].dim)
    names = shape_names(kept)
    runs = [training.run_record(src, config, args.seed) for src in kept]
    group = shapes.group_run_record(runs, names)
    return run_in_out(out, total, lambda: _train_group(args, geometries, kept, names, runs, group, config, total, out))


def _train_group(args, geometries, sources, names, runs, group, config, total: int, out: pathlib.Path) -> int:
    import jax

    from dmf.model import network, training
    from dmf.model.training import shapes

    checkpoint = out / shapes.GROUP_CHECKPOINT
    dirs = [out / n for n in names]
    resume = False
    if not args.overwrite:
        try:
            existing = [training.existing_run(d, r) for d, r in zip(dirs, runs)]
        except DmfInputError as e:
            raise DmfInputError(f"--out {out}: {e}; --overwrite starts over") from None
        if all(e.holds == "a finished model" and not e.differences for e in existing):
            print(f"dmf train: {out} already holds the finished models of these {len(dirs)} runs; nothing to do "
                  f"(--overwrite trains them again)", file=sys.stderr)
            return 0
        if checkpoint.is_file():
            step, recorded = training.checkpoint_info(checkpoint)
            differences = shapes.group_differences(recorded, group)
            if differences:
                raise DmfInputError(f"--out {out} holds a checkpoint of another group ({'; '.join(differences[:3])}); "
                                    f"--overwrite starts over there (or give another --out)")
            resume = True
            print(f"dmf train: resuming step {step} of {total} for {len(dirs)} shapes from {checkpoint}",
                  file=sys.stderr)
        else:
            for d, e in zip(dirs, existing):
                if e.holds != "nothing" and e.differences:
                    raise DmfInputError(f"--out {d} holds {e.holds} of another run, differing in "
                                        f"{', '.join(e.differences)}; --overwrite starts over there")

    logs = [training.read_log(d / training.LOG) for d in dirs] if resume else [[] for _ in dirs]
    t0 = time.perf_counter()
    mesh = shapes.shape_mesh()
    print(f"dmf train: {len(dirs)} shapes on {mesh.devices.size} device(s) "
          f"({shapes.padded_count(len(dirs), mesh)} slots); building sample pools", file=sys.stderr)
    pools = shapes.build_pools_parallel(geometries, config, args.seed, source_ids=[r["source"] for r in runs],
                                        cache_dir=out / POOL_CACHE)

    def discard_old_models(step):
        for d in dirs:
            training.discard_model(d)
    result = shapes.train_shapes(geometries, config, seed=args.seed, checkpoint_path=checkpoint, resume=resume,
                                 show_progress=not args.quiet, pools=pools, logs=logs,
                                 time_budget_s=_remaining(config.time_budget_s, t0), run=group, log_dirs=dirs,
                                 on_checkpoint=discard_old_models if args.overwrite else None, mesh=mesh)
    if not result[0].log:
        raise DmfInputError(f"--time-budget {config.time_budget_s:g} s ran out before the first step "
                            f"(the sample pools took {time.perf_counter() - t0:.1f} s); nothing written")
    wall = round(time.perf_counter() - t0, 3)
    for d, name, src, geometry, res in zip(dirs, names, sources, geometries, result):
        config_dict = training.model_config(res.params, config, preset=args.preset, source=src, geometry=geometry,
                                            seed=args.seed)
        metrics = {"steps": total, "steps_done": res.steps_done, "param_count": network.param_count(res.params),
                   "wall_s": wall, "pool_s": round(res.pool_seconds, 3), "final": res.log[-1] if res.log else {},
                   "group": {"shapes": len(dirs), "devices": int(mesh.devices.size), "name": name,
                             "processes": jax.process_count()}}
        (d / AO_FILE).unlink(missing_ok=True)
        training.save_trained_model(d, res.params, config_dict, res.log, metrics)
        print(f"dmf train: wrote {d}", file=sys.stderr)
    if getattr(args, "ao_calibration", True):
        for d, geometry, res in zip(dirs, geometries, result):
            calibrate_ao(d, res.params, geometry, args.seed)
    return 0
