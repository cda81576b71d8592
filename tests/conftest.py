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

import fcntl  # noqa: E402
import pathlib  # noqa: E402

import jax  # noqa: E402
import pytest  # noqa: E402
from hypothesis import settings  # noqa: E402

jax.config.update("jax_numpy_dtype_promotion", "strict")
jax.config.update("jax_numpy_rank_promotion", "raise")

from dmf.geometry import shared_dir  # noqa: E402  (after the strict modes: dmf's import-time arrays obey them too)
from dmf.cli import main as dmf_main  # noqa: E402
from training_testing import icosphere_ply  # noqa: E402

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


TINY_MODEL_ARGS = ["--preset", "quick", "--steps", "30", "--lbfgs-steps", "0", "--no-ao-calibration", "--quiet"]


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory):
    """(model directory, mesh) of one tiny trained model shared by the whole run: the commands' checks need a
    real model directory with a surface, not a good one, so it is trained once (30 SGD steps on an icosphere: the
    fewest that leave a zero set and a solid for `dmf mesh` and `dmf proxies`; no MFAO
    calibration). Under xdist the workers share it through a lock file in the run's common temp folder, so
    it is trained once per run, not once per worker. Tests copy it before changing anything in it."""
    base = tmp_path_factory.getbasetemp()
    root = (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "dmf-tiny-model"
    root.mkdir(exist_ok=True)
    mesh, model = root / "sphere.ply", root / "m"
    with open(root / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # the first worker trains; the other waits, then finds the model
        if not (model / "params.npz").exists():
            icosphere_ply(root)
            assert dmf_main(["train", str(mesh), "--out", str(model), *TINY_MODEL_ARGS]) == 0
    return model, mesh
