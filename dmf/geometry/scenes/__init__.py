"""Analytic scenes: signed distance, backface distance and medial fields in closed form.

`Scene` and the primitives are in `dmf.geometry.scenes.primitives` (with the conventions for Φ, b and M), the bound
algebra behind the conservative backface distances in `dmf.geometry.scenes.bounds`, the BDF paper's scenes in
`dmf.geometry.scenes.bdf_scenes`, unions and transforms in `dmf.geometry.scenes.combinators`, and the named scenes in
`dmf.geometry.scenes.registry`. `get_scene(name)` returns the same object every time, so jit caches hit.
"""
from dmf.geometry.scenes.bdf_scenes import (
    gears,
    mountain,
    mountain_height as mountain_height,  # public, though never in __all__
    spheres_lattice,
)
from dmf.geometry.scenes.combinators import sdf_and_grad, transform, union
from dmf.geometry.scenes.primitives import Scene, box, capsule, sphere, torus
from dmf.geometry.scenes.registry import SCENE_NAMES, SCENES, TRAINABLE_SCENE_NAMES, get_scene

__all__ = [
    "Scene",
    "sphere",
    "box",
    "torus",
    "capsule",
    "spheres_lattice",
    "gears",
    "mountain",
    "union",
    "transform",
    "sdf_and_grad",
    "SCENES",
    "SCENE_NAMES",
    "TRAINABLE_SCENE_NAMES",
    "get_scene",
]
