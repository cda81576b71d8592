"""Helpers shared by the tests/test_training_*.py files. Not a test module: pytest collects nothing here."""
import os
import pathlib
import sys

import trimesh

RADIUS = 0.5  # the icosphere normalised to extent 1


def icosphere_ply(directory: pathlib.Path) -> pathlib.Path:
    """A unit icosphere (642 vertices) written as PLY."""
    path = pathlib.Path(directory) / "sphere.ply"
    trimesh.creation.icosphere(subdivisions=3, radius=1.0).export(path)
    return path


def dmf_command(*args):
    """(argv, env) running `dmf ARGS` in a subprocess on the CPU."""
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS="")
    return [sys.executable, "-m", "dmf.cli", *map(str, args)], env
