"""dmf.chunking: chunked evaluation equals one direct call, for every remainder, and compiles once."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dmf.chunking import map_chunked, power_of_two_chunk

CHUNK = 16
SIZES = [1, CHUNK - 1, CHUNK, CHUNK + 1, 3 * CHUNK + 5]


def _points(n):
    return np.random.default_rng(n).normal(size=(n, 3))


def _rowwise(x):
    # Exactly rounded operations only, so a direct call of any batch shape gives the same bits.
    return jnp.maximum(x[:, 0], x[:, 1]) - jnp.abs(x[:, 2])


@pytest.mark.parametrize("pad", ["edge", "zero"])
@pytest.mark.parametrize("n", SIZES)
def test_equals_direct_call(n, pad):
    x = _points(n)
    got = map_chunked(jax.jit(_rowwise), x, CHUNK, pad=pad)
    assert isinstance(got, np.ndarray) and got.shape == (n,) and got.dtype == np.float32
    np.testing.assert_array_equal(got, np.asarray(_rowwise(jnp.asarray(x, jnp.float32))))


@pytest.mark.parametrize("n", SIZES)
def test_pytree_outputs(n):
    x = _points(n)

    def fn(p):
        return {"max": jnp.max(jnp.abs(p), axis=-1), "pair": (p * 2.0, jnp.argmax(p, axis=-1))}

    got = map_chunked(jax.jit(fn), x, CHUNK)
    want = jax.tree_util.tree_map(np.asarray, fn(jnp.asarray(x, jnp.float32)))
    assert jax.tree_util.tree_structure(got) == jax.tree_util.tree_structure(want)
    for g, w in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)):
        assert isinstance(g, np.ndarray) and g.shape[0] == n
        np.testing.assert_array_equal(g, w)


@pytest.mark.parametrize("pad", ["edge", "zero"])
def test_compiles_once(pad):
    traces = []

    @jax.jit
    def fn(p):
        traces.append(p.shape)
        return p[:, 0] + 1.0

    for n in SIZES:
        map_chunked(fn, _points(n), CHUNK, pad=pad)
    assert traces == [(CHUNK, 3)]


def test_padding_rows_are_the_chosen_fill():
    seen = []
    map_chunked(lambda p: seen.append(np.asarray(p)) or p[:, 0], _points(3), 5, pad="edge")
    np.testing.assert_array_equal(seen[0][3:], np.repeat(seen[0][2:3], 2, axis=0))
    seen.clear()
    map_chunked(lambda p: seen.append(np.asarray(p)) or p[:, 0], _points(3), 5, pad="zero")
    np.testing.assert_array_equal(seen[0][3:], 0.0)


def test_dtype_and_progress():
    x = np.arange(10, dtype=np.int64)
    starts = []

    def progress(it):
        for s in it:
            starts.append(s)
            yield s

    got = map_chunked(lambda p: p * 2, x, 4, dtype=None, progress=progress)
    np.testing.assert_array_equal(got, x * 2)
    assert starts == [0, 4, 8]


def test_empty_input_keeps_output_structure():
    got = map_chunked(jax.jit(lambda p: {"a": p[:, 0], "b": p}), np.zeros((0, 3)), CHUNK)
    assert got["a"].shape == (0,) and got["b"].shape == (0, 3)


def test_bad_arguments():
    with pytest.raises(ValueError):
        map_chunked(_rowwise, _points(3), CHUNK, pad="reflect")
    with pytest.raises(ValueError):
        map_chunked(_rowwise, _points(3), 0)


def test_power_of_two_chunk():
    assert power_of_two_chunk(0, 1 << 15) == 256
    assert power_of_two_chunk(1, 1 << 15) == 256
    assert power_of_two_chunk(256, 1 << 15) == 256
    assert power_of_two_chunk(257, 1 << 15) == 512
    assert power_of_two_chunk(5000, 1 << 15) == 8192
    assert power_of_two_chunk(1 << 15, 1 << 15) == 1 << 15
    assert power_of_two_chunk(10 ** 6, 1 << 15) == 1 << 15
    # Below the floor the floor wins, even over a smaller chunk (the shapes exact.py has always used).
    assert power_of_two_chunk(100, 128) == 256
