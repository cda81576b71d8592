"""The optional backface head (issue 15 item 5): `dmf train --bdf` supervises b ≥ Φ by the exact backface
distance, the model records it, and the backface tracer runs on the trained network."""
import jax.numpy as jnp
import numpy as np
import OpenImageIO as oiio
import pytest

from dmf.cli import main
from dmf.geometry import load_geometry
from dmf.fields import field_from_network
from dmf.model import model_io, network
from dmf.render import render
from dmf.render.camera import orbit
from dmf.render.tracers import Tracer


@pytest.fixture(scope="module")
def torus_with_bdf(tmp_path_factory):
    out = tmp_path_factory.mktemp("bdf") / "torus"
    # The whole quick preset: after its SGD phase alone Φ is still far from the torus's distance.
    assert main(["train", "torus", "--bdf", "--preset", "quick",
                 "--out", str(out), "--quiet", "--no-ao-calibration"]) == 0
    return out


def _log_error(b, target, s=0.1):
    return float(np.median(np.abs(np.log(np.maximum(b, 0) + s) - np.log(target + s))))


@pytest.mark.slow
def test_train_with_bdf_learns_the_backface_distance_beyond_phi(torus_with_bdf):
    params, config = model_io.load_model(torus_with_bdf)
    assert config["network"]["backface_head"] and config["train"]["weights"]["backface"] == 10.0
    # The training cube holds the torus scene's sample box (bounds ±1.3 and ±0.3, padded by 0.1).
    assert config["network"]["backface_extent"] == pytest.approx(1.4)
    geometry = load_geometry("torus")
    x = np.random.default_rng(0).uniform(-1.4, 1.4, (4000, 3)) * np.array([1.0, 1.0, 0.4])
    sdf, b_exact = geometry.signed_distance(x), geometry.backface_distance(x)
    out = network.apply(params, jnp.asarray(x, jnp.float32))
    b, phi = np.asarray(out.backface), np.asarray(out.sdf)
    far = (sdf > 0.05) & np.isfinite(b_exact)
    # By construction b = Φ inside and b ≥ Φ outside; learned, b is nearer b* than Φ is (the step
    # sphere tracing takes).
    assert np.array_equal(b[phi <= 0], phi[phi <= 0]) and np.all(b[phi > 0] >= phi[phi > 0])
    assert _log_error(b[far], b_exact[far]) < 0.6 * _log_error(phi[far], b_exact[far])


@pytest.mark.slow
def test_backface_tracing_on_the_trained_network_stops_on_its_zero_set(torus_with_bdf, tmp_path):
    exr = tmp_path / "b.exr"
    assert main(["render", "--model", str(torus_with_bdf), "--tracer", "backface", "--res", "24", "--out",
                 str(exr)]) == 0
    assert oiio.ImageBuf(str(exr)).spec().width == 24
    params, _ = model_io.load_model(torus_with_bdf)
    field = field_from_network(params)
    assert field.bdf is not None
    camera = orbit(30.0, 35.0, 4.0, width=32, height=24)
    images = render(field, params, camera, Tracer("backface"))
    hit = np.asarray(images.hit)
    # Every hit is on the network's surface (the tracer stops at |b| = |Φ| below its tolerance), whatever
    # the steps were. (How many of sphere tracing's hits it keeps: BUILD_NOTES, issue 15 item 5.)
    assert hit.sum() > 20
    phi = np.asarray(network.sdf(params, jnp.asarray(np.asarray(images.position)[hit])))
    assert np.max(np.abs(phi)) < 1e-2


def test_the_backface_tracer_on_a_model_without_the_head_is_one_line(tiny_model, tmp_path, capsys):
    model, _ = tiny_model  # trained without --bdf
    capsys.readouterr()
    assert main(["render", "--model", str(model), "--tracer", "backface", "--res", "8", "--out",
                 str(tmp_path / "x.exr")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "dmf train --bdf" in err[-1] and not (tmp_path / "x.exr").exists()
    assert main(["train", "sphere", "--bdf", "-1", "--out", str(tmp_path / "y")]) == 2
    assert "--bdf takes a positive loss weight" in capsys.readouterr().err
