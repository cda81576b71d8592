"""The MFAO `ao` channel of `dmf render` and the `ao` array of `dmf trace --ao mfao`."""
import numpy as np

from dmf.apps.ambient_occlusion import RELEASE_CONSTANTS
from dmf.atomic import load_npz
from dmf.cli import main
from dmf.render.exr import read_exr


def test_render_and_trace_write_mfao(tmp_path):
    out = tmp_path / "r.exr"
    assert main(["render", "--scene", "capsule", "--tracer", "sphere", "--res", "24", "--ao", "mfao", "--out", str(out)]) == 0
    channels, _ = read_exr(out)
    hit = channels["trace.hit"] > 0.5
    assert hit.any() and np.all(channels["ao"][~hit] == 0.0)
    # A capsule is convex: M⁺ = ∞ just outside it, so MFAO saturates to 1 at every hit.
    np.testing.assert_allclose(channels["ao"][hit], 1.0)

    rays = np.array([[0.0, 0.0, 3.0, 0.0, 0.0, -1.0], [0.0, 3.0, 0.0, 0.0, -1.0, 0.0], [5.0, 5.0, 5.0, 1.0, 0.0, 0.0]])
    np.save(tmp_path / "rays.npy", rays)
    assert main(["trace", "--scene", "torus", "--tracer", "medial", "--rays", str(tmp_path / "rays.npy"), "--ao", "mfao", "--out", str(tmp_path / "t.npz")]) == 0
    t = load_npz(tmp_path / "t.npz")
    assert t["ao"].shape == (3,) and t["ao"][2] == 0.0 and not t["hit"][2]
    assert np.all((t["ao"][t["hit"]] >= RELEASE_CONSTANTS.floor) & (t["ao"][t["hit"]] <= 1.0))


def test_ao_needs_a_medial_field(tmp_path, capsys):
    out = tmp_path / "b.exr"
    assert main(["render", "--scene", "box", "--tracer", "sphere", "--res", "8", "--ao", "mfao", "--out", str(out)]) == 2
    assert "medial" in capsys.readouterr().err and not out.exists()
