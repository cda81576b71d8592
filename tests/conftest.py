"""Strict test configuration, in the manner of equinox's.

- Two host CPU devices, so sharding/pmap-style code paths are exercised on a laptop.
- Strict dtype promotion: silent float64/int promotions are bugs in a float32 codebase.
- The one jaxopt deprecation warning on import is filtered (pyproject.toml), nothing else.
- One persistent XLA compilation cache for the whole run (.pytest_cache/jax-compilation-cache), shared by
  both xdist workers and every `dmf` subprocess a test starts (they inherit the environment): many tests
  compile the same training step or tracer, and compilation is most of their time on a CPU. The cache is
  keyed by the program, the flags and the JAX version, so a hit runs the same executable.
"""
import os

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(os.path.dirname(os.path.dirname(
    os.path.abspath(__file__))), ".pytest_cache", "jax-compilation-cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")

import pathlib  # noqa: E402

import jax  # noqa: E402
import pytest  # noqa: E402
from hypothesis import settings  # noqa: E402

jax.config.update("jax_numpy_dtype_promotion", "strict")
jax.config.update("jax_numpy_rank_promotion", "raise")

from dmf.geometry import shared_dir  # noqa: E402  (after the strict modes: dmf's import-time arrays obey them too)

# CI must not be flaky: there hypothesis draws the same examples every run (locally it keeps exploring).
settings.register_profile("ci", derandomize=True, deadline=None, print_blob=True)
settings.register_profile("dev", deadline=None)
settings.load_profile("ci" if os.environ.get("CI") else "dev")

SHARED = shared_dir()  # ../shared beside the checkout, or $DMF_SHARED
MESHES = SHARED / "meshes"


def shared_mesh(name: str) -> pathlib.Path:
    """Path of a ../shared test mesh, or skip the test with the reason."""
    path = MESHES / name
    if not path.exists():
        pytest.skip(f"../shared/meshes/{name} is absent (tests on shared data need ../shared beside the repo)")
    return path


@pytest.fixture
def key():
    return jax.random.PRNGKey(0)
