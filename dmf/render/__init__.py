"""Cameras (`camera`), the tracers (`tracers`), the jit-able and differentiable renderer (`renderer`), EXR output
(`exr`), tracing metrics (`metrics`) and host-side view helpers for experiments (`views`).

    from dmf.render import render, Tracer
    images = jax.jit(render)(field, params, camera, Tracer("medial"))

Layer 4 of the pipeline: it imports the base modules and the layers below (geometry, model, fields)."""
from dmf.render.camera import Camera, camera_rays, framing_distance, look_at, orbit, orbit_views
from dmf.render.renderer import (
                                 ALBEDO,
                                 AMBIENT,
                                 OVERHEAD_LIGHT,
                                 Images,
                                 RayOutputs,
                                 default_light,
                                 images_from_rays,
                                 iteration_stats,
                                 render,
                                 ray_mesh,
                                 render_rays,
                                 shade,
                                 trace_in_chunks,
)
from dmf.render.tracers import TRACERS, Tracer, trace

__all__ = ["render", "render_rays", "ray_mesh", "trace_in_chunks", "images_from_rays", "iteration_stats", "shade",
           "default_light", "RayOutputs", "Images", "ALBEDO", "AMBIENT", "OVERHEAD_LIGHT", "Tracer", "TRACERS",
           "trace", "Camera", "look_at", "orbit", "orbit_views", "framing_distance", "camera_rays"]
