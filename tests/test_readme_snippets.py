"""Every ```python block of README.md runs as printed, in a fresh interpreter, in an empty folder.

A snippet that reads a trained model finds `runs/torus_quick` there, as a reader who ran the README's
`dmf train torus --preset quick` would.
"""
import pathlib
import re
import subprocess
import sys

import jax
import pytest

from dmf.geometry import load_geometry
from dmf.model import network, training

README = pathlib.Path(__file__).resolve().parent.parent / "README.md"
BLOCK = re.compile(r"^```python\n(.*?)^```", re.MULTILINE | re.DOTALL)


def python_blocks() -> list[tuple[int, str]]:
    """(line number of the opening fence, code) of each ```python block."""
    text = README.read_text(encoding="utf-8")
    return [(text.count("\n", 0, m.start()) + 1, m.group(1)) for m in BLOCK.finditer(text)]


def test_the_readme_has_python_snippets():
    assert len(python_blocks()) >= 2


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    """An empty folder holding only runs/torus_quick, the model directory `dmf train torus --preset quick`
    writes there, with the network's initial params: the snippets check the API, not the model's quality,
    and a training run would cost the test its compile (10-70 s here)."""
    root = tmp_path_factory.mktemp("readme")
    geometry = load_geometry("torus")
    config = training.preset("quick", geometry.dim)
    params = network.init(jax.random.PRNGKey(0), config.network)
    config_dict = training.model_config(params, config, preset="quick", source="torus", geometry=geometry, seed=0)
    training.save_trained_model(root / "runs" / "torus_quick", params, config_dict, [], {"steps_done": 0})
    return root


# Snippets that split work over several devices, differentiate a render or step MJX are the slow tier's (they
# compile the sharded program, the render's gradient or MJX's step, 6-16 s; tests/test_render.py and
# tests/test_proxy_export.py check the same paths in the fast tier).
@pytest.mark.parametrize("line,code", [
    pytest.param(line, code, id=f"README.md:{line}",
                 marks=pytest.mark.slow if any(s in code for s in ("set_mesh", "jax.grad", "mjx")) else ())
    for line, code in python_blocks()])
def test_readme_snippet_runs(line, code, workdir, tmp_path):
    script = tmp_path / f"readme_line_{line}.py"
    script.write_text(code, encoding="utf-8")
    # A fresh interpreter, as a reader pasting the block would have: no test-only JAX settings, nothing
    # imported by an earlier snippet. The working directory is the fixture's folder (runs/ is there).
    proc = subprocess.run([sys.executable, str(script)], cwd=workdir, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"README.md line {line}: the snippet failed\n{proc.stdout}\n{proc.stderr[-4000:]}"
