"""The user's .npy arrays: every problem is one DmfInputError."""
import numpy as np
import pytest

from dmf.errors import DmfInputError
from dmf.inputs import load_array, load_points, load_rays


def test_points_and_rays_load_as_float64(tmp_path):
    np.save(tmp_path / "p.npy", np.arange(6, dtype=np.int32).reshape(2, 3))
    p = load_points(tmp_path / "p.npy")
    assert p.dtype == np.float64 and p.shape == (2, 3)
    np.save(tmp_path / "r.npy", np.array([[0, 0, 3, 0, 0, -1.0000001], [1, 2, 3, 0.6, 0.8, 0]]))
    o, d = load_rays(tmp_path / "r.npy")
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(o[1], [1, 2, 3])


@pytest.mark.parametrize("array, message", [
    (np.zeros((0, 3)), "non-empty"),
    (np.zeros((2, 4)), r"\(N, 3\)"),
    (np.zeros(3), r"\(N, 3\)"),
    (np.array([[0.0, np.nan, 0.0]]), "NaN or inf"),
    (np.array([["a", "b", "c"]]), "numeric"),
])
def test_bad_arrays(tmp_path, array, message):
    np.save(tmp_path / "a.npy", array)
    with pytest.raises(DmfInputError, match=message):
        load_array(tmp_path / "a.npy", 3, "points")


def test_missing_pickled_and_non_unit(tmp_path):
    with pytest.raises(DmfInputError, match="points file not found"):
        load_points(tmp_path / "nope.npy")
    np.save(tmp_path / "o.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(DmfInputError, match="cannot read points"):
        load_points(tmp_path / "o.npy")
    np.save(tmp_path / "r.npy", np.array([[0, 0, 0, 0, 0, 2.0]]))
    with pytest.raises(DmfInputError, match="direction 0 has length 2"):
        load_rays(tmp_path / "r.npy")


@pytest.mark.parametrize("array, warning", [
    (np.array([[0.1, 0.2, 0.3]], np.float16), "float16"),
    (np.array([[1, 2, 2**24 + 1]], np.int64), "beyond 2\\^24"),
    (np.array([[-(2**30), 0, 0]], np.int32), "beyond 2\\^24"),
])
def test_lossy_inputs_are_read_and_said_to_be(tmp_path, array, warning):
    np.save(tmp_path / "p.npy", array)
    with pytest.warns(UserWarning, match=warning):
        points = load_points(tmp_path / "p.npy")
    np.testing.assert_array_equal(points, array.astype(np.float64))  # read exactly as given


@pytest.mark.parametrize("array", [np.array([[1, 2, 3]], np.int64), np.array([[2**24, -(2**24), 0]], np.int32),
                                   np.array([[0.1, 0.2, 0.3]], np.float32)])
def test_exact_inputs_give_no_warning(tmp_path, array):
    import warnings

    np.save(tmp_path / "p.npy", array)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_points(tmp_path / "p.npy")


def test_json_is_strict_with_null_for_nan_and_inf(tmp_path):
    import json

    from dmf.atomic import save_json
    from dmf.inputs import json_sha256

    value = {"a": float("nan"), "b": [np.float32(np.inf), -np.inf, 1.5], "c": np.arange(2), "d": (1, None)}
    save_json(tmp_path / "x.json", value)
    text = (tmp_path / "x.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    back = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-standard JSON constant {c}"))
    assert back == {"a": None, "b": [None, None, 1.5], "c": [0, 1], "d": [1, None]}
    assert json_sha256(value) == json_sha256(back)
