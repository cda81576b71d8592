"""A render of a field source written to disk: the EXR, its preview PNG and its stats JSON, as `dmf render`
writes them and `dmf demo` reads them back.

    source = load_field_source(model="runs/bunny_default")
    camera, t_max = framed_orbit(source, 30.0, 20.0, width=256)
    stats = render_to_files(source, camera, Tracer("medial", t_max=t_max), RenderFiles("b.exr", "b.png", "b.json"),
                            chunk=65536)
"""
from __future__ import annotations

import os
import sys
from typing import NamedTuple

import numpy as np

from dmf.apps.sources import FieldSource, render_metadata, render_source
from dmf import atomic
from dmf.render.camera import Camera
from dmf.render.exr import render_channels, write_exr, write_preview_png
from dmf.render.tracers import Tracer


class RenderFiles(NamedTuple):
    exr: str | os.PathLike
    preview: str | os.PathLike | None = None  # a tone-mapped PNG of the shaded image
    stats: str | os.PathLike | None = None  # iteration statistics, timings and the render's metadata


def render_to_files(source: FieldSource, camera: Camera, tracer: Tracer, files: RenderFiles, chunk: int,
                    shadows: bool = False, mfao: bool = False, mesh=None, write: bool = True) -> dict:
    """Render the source (`render_source`: `chunk` rays per jitted call, split over ``mesh``'s devices if
    given) and, if `write`, replace the files together and print one line of the figures on stderr; the
    render's stats. Every process of a shared render renders, and one writes."""
    desc = f"render {camera.width}x{camera.height} {tracer.kind}"
    rendered = render_source(source, camera, tracer, chunk, shadows, mfao=mfao, desc=desc, mesh=mesh)
    stats = rendered.stats
    if not write:
        return stats
    metadata = render_metadata(source, camera, tracer, shadows)
    channels = render_channels(rendered.images, rendered.ao)
    rgb, hit = rendered.images.rgb, rendered.images.hit
    # Only the EXR's channels (and the preview's rgb and hit) are kept past this point: at 4096² the other
    # whole-image arrays are some 400 MiB that would otherwise sit beside the writer's interleaved copy.
    del rendered
    # The EXR, preview and stats replace their files together: if the preview or the stats cannot be written
    # (a full disk), no new EXR is left without them, and every old file is still there.
    outputs = [files.exr] + [p for p in (files.preview, files.stats) if p]
    with atomic.atomic_outputs(outputs) as temps:
        write_exr(temps[0], channels, metadata)
        del channels
        if files.preview:
            write_preview_png(temps[1], rgb, hit.astype(np.float32))
        if files.stats:
            atomic.save_json(temps[-1], {"stats": stats, **metadata})
    h = stats["iterations_hit"]["mean"]
    print(f"dmf: {files.exr}: {camera.width}x{camera.height} {tracer.kind}, hit {stats['hit_fraction']:.3f}, "
          f"iterations {stats['iterations_all']['mean']:.2f} (hit {h if h is None else round(h, 2)}), "
          f"compile {stats['compile_s']:.2f} s, run {stats['run_s']:.2f} s", file=sys.stderr)
    return stats


__all__ = ["RenderFiles", "render_to_files"]
