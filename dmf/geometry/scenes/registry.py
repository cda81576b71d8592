"""The registered scenes by name: one object each, so a scene is a stable static argument under jit."""
from __future__ import annotations

from dmf.errors import DmfInputError
from dmf.geometry.scenes.bdf_scenes import gears, mountain, spheres_lattice
from dmf.geometry.scenes.primitives import Scene, box, capsule, sphere, torus

SCENES: dict[str, Scene] = {
    "sphere": sphere(),
    "box": box(),
    "torus": torus(),
    "capsule": capsule(),
    "spheres": spheres_lattice(),
    "gears": gears(),
    "mountain": mountain(),
}

# Sorted, so that a CLI can offer them as its choices in a stable order.
SCENE_NAMES: tuple[str, ...] = tuple(sorted(SCENES))
# The scenes `dmf train` can train: training supervises M by the exact medial field, which only these have
# in closed form.
TRAINABLE_SCENE_NAMES: tuple[str, ...] = tuple(n for n in SCENE_NAMES if SCENES[n].medial is not None)


def get_scene(name: str) -> Scene:
    """The registered scene `name` (the same object on every call, so it is a stable static argument)."""
    try:
        return SCENES[name]
    except KeyError:
        raise DmfInputError(f"unknown scene {name!r}; choose from {', '.join(SCENE_NAMES)}") from None
