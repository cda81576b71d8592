"""Bounded memory of `dmf fields MODEL_DIR` (issue 12 item 8): the streamed evaluation gives the very numbers of
the whole-array one, and its peak host memory is the outputs plus a chunk's worth, not a multiple of them.
(The 10⁷-point and 4096² figures are measured by benchmarks/memory_bounds.py, not here.)"""
import tracemalloc

import jax
import numpy as np
import pytest

from dmf.chunking import iter_chunked, map_chunked
from dmf.geometry.mesh import Normalization
from dmf.model import model_io, network
from dmf.model.training import preset

NORM = Normalization(center=np.array([10.0, -2.0, 3.0]), scale=0.25)
CONFIG = {"normalization": NORM.as_dict()}


@pytest.fixture(scope="module")
def params():
    return network.init(jax.random.PRNGKey(0), preset("quick").network)


def _points(n, seed=3):
    return np.random.default_rng(seed).uniform(-4, 4, (n, 3)) + NORM.center


def _whole_array_fields(params, points, chunk):
    """fields_at as it was before streaming: everything at once, then converted."""
    x = NORM.to_normalized(np.asarray(points, np.float64)).astype(np.float32)

    @jax.jit
    def fn(p):
        out = network.apply(params, p)
        phi, grad = network.sdf_and_gradient(params, p)
        m = network.signed_medial(out)
        return {"sdf": phi, "grad": grad, "grad_head": out.grad, "medial": m, "medial_inner": out.medial_inner,
                "medial_outer": out.medial_outer, "medial_center": network.medial_center_from(p, phi, grad, m)}

    out = map_chunked(fn, x, chunk)
    for k in ("sdf", "medial", "medial_inner", "medial_outer"):
        out[k] = NORM.length_to_mesh(out[k].astype(np.float64))
    out["medial_center"] = NORM.to_mesh(out["medial_center"].astype(np.float64))
    return out


def test_streamed_fields_equal_the_whole_array_evaluation(params):
    chunk = 256
    pts = _points(3 * chunk + 5)
    got = model_io.fields_at(params, CONFIG, pts, chunk=chunk)
    want = _whole_array_fields(params, pts, chunk)
    assert list(got) == list(want)
    for k in want:
        assert got[k].dtype == want[k].dtype and got[k].shape == want[k].shape, k
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)


def test_iter_chunked_gives_map_chunked_in_pieces():
    x = np.random.default_rng(0).normal(size=(37, 3))
    fn = jax.jit(lambda p: {"a": p.sum(1), "b": p * 2})
    pieces = list(iter_chunked(fn, x, 8))
    assert [s for s, _ in pieces] == [0, 8, 16, 24, 32] and len(pieces[-1][1]["a"]) == 5
    whole = map_chunked(fn, x, 8)
    for k in whole:
        np.testing.assert_array_equal(np.concatenate([p[k] for _, p in pieces]), whole[k])
    assert list(iter_chunked(fn, x[:0], 8)) == []


def test_model_fields_closest_in_slices_equals_whole_array(params, tmp_path, monkeypatch):
    from dmf.cli.commands import fields

    model_io.save_model(tmp_path / "m", params, {**CONFIG, "preset": "quick"})
    pts = _points(1000)
    monkeypatch.setattr(fields, "CLOSEST_SLICE", 64)
    out = fields.model_fields(tmp_path / "m", pts)
    unit = out["grad"] / np.maximum(np.linalg.norm(out["grad"], axis=1, keepdims=True), 1e-12)
    want = pts - out["sdf"][:, None] * unit
    assert out["closest"].dtype == want.dtype
    np.testing.assert_array_equal(out["closest"], want)


def test_fields_at_peak_host_memory_is_the_outputs_plus_a_chunk(params):
    """numpy's allocations (tracemalloc sees them all) peak at the output arrays, the float32 copy of the points
    and O(chunk) per-chunk temporaries: the old whole-array path held float64 copies of the points, a list of
    every chunk's outputs and their concatenation besides, half as much again as this bound at this size."""
    n, chunk = 400_000, 16384
    pts = _points(n)
    model_io.fields_at(params, CONFIG, pts[:10], chunk=chunk)  # compile outside the measurement
    tracemalloc.start()
    try:
        out = model_io.fields_at(params, CONFIG, pts, chunk=chunk)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    outputs = sum(v.nbytes for v in out.values())
    bound = outputs + n * 3 * 4 + 32 * chunk * 8  # + 4 MiB; measured: + 1.5 MiB
    assert peak <= bound, (peak / 2**20, bound / 2**20)


def test_scene_fields_in_chunks_equal_one_chunk(tmp_path, monkeypatch):
    """`dmf fields SCENE` streams its points in chunks (issue 25); small chunks with a padded last one give the
    values of one chunk holding every point, on a scene with M and on one without."""
    from dmf.cli.commands import fields

    pts = np.random.default_rng(5).uniform(-1.6, 1.6, (1000, 3))
    for name in ("torus", "box"):
        whole = fields.scene_fields(name, pts, cap=7.0)
        monkeypatch.setattr(fields, "SCENE_CHUNK", 96)  # 10 full chunks and a padded one of 40
        chunked = fields.scene_fields(name, pts, cap=7.0)
        monkeypatch.undo()
        for key in whole:
            np.testing.assert_allclose(chunked[key], whole[key], rtol=1e-6, atol=1e-6, err_msg=f"{name} {key}")
        assert np.all(np.isfinite(whole["sdf"])) and (name == "box") == bool(np.all(np.isnan(whole["medial"])))
    assert fields.scene_fields("torus", np.zeros((0, 3)), cap=7.0)["sdf"].shape == (0,)


@pytest.mark.slow
def test_scene_fields_hold_no_whole_array_temporaries(monkeypatch):
    """Host memory beyond the outputs stays about one chunk's worth: 200,000 points in chunks of 4096 peak
    1.0 MB over the outputs (traced by tracemalloc, which sees numpy's buffers); the whole-array version of
    before issue 25 peaked 16.6 MB over them."""
    import tracemalloc
    import warnings

    from dmf.cli.commands import fields

    pts = np.random.default_rng(0).uniform(-1.5, 1.5, (200_000, 3))
    monkeypatch.setattr(fields, "SCENE_CHUNK", 4096)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fields.scene_fields("torus", pts[:4096], 7.0)  # compiled before measuring
        tracemalloc.start()
        try:
            out = fields.scene_fields("torus", pts, 7.0)
            _, peak = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
    beyond = peak - sum(v.nbytes for v in out.values())
    assert beyond < 4e6, beyond
