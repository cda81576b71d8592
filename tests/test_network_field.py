"""The network as a field for the tracers (issue 24): the medial sphere's direction is the autodiff ∇Φ, and
outside the box its training samples came from M is |Φ| (docs/levers.md L6, docs/derivations.md D17)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tracing_testing import random_tiny_network_params


@pytest.fixture(scope="module")
def random_tiny_network():
    """A random (untrained) network whose gradient head differs from its ∇Φ."""
    return random_tiny_network_params()


def test_network_fields_step_along_the_autodiff_gradient(random_tiny_network):
    """The medial sphere's direction of a trained network is ∇Φ by autodiff, not the gradient head (the head is
    smoothed across the jumps of ∇Φ and tilted spheres into surfaces; docs/levers.md L6): on every path the
    tracers read (one point, a batch, the lane pool's outside split, and the combined tracer's field)."""
    from dmf.fields.field import NETWORK_BACKFACE_FIELD, NETWORK_FIELD
    from dmf.model import network

    params = random_tiny_network
    x = jax.random.uniform(jax.random.PRNGKey(1), (300, 3), minval=-1.0, maxval=1.0)
    grad = jax.jit(jax.vmap(jax.grad(lambda p: network.apply(params, p).sdf)))(x)
    out = jax.jit(network.apply)(params, x)
    head_gap = float(jnp.max(jnp.abs(out.grad - grad)))
    assert head_gap > 1e-2  # the untrained head differs, so the check below can tell the two apart
    phi, g, m = jax.jit(NETWORK_FIELD.medial)(params, x)
    phi_1, g_1, m_1 = jax.jit(NETWORK_FIELD.medial)(params, x[7])
    phi_o, g_o, m_o, _ = jax.jit(NETWORK_FIELD.medial_outside)(params, x)
    for value in (g, g_o):
        np.testing.assert_allclose(np.asarray(value), np.asarray(grad), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(g_1), np.asarray(grad[7]), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(phi), np.asarray(out.sdf), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(np.asarray(m), np.asarray(network.signed_medial(out)), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(float(m_1), float(m[7]), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(m_o), np.asarray(out.medial_outer), rtol=1e-6, atol=1e-7)
    bdf_params = network.init(jax.random.PRNGKey(2), network.NetworkConfig(
        fourier_features=4, width=16, depth=1, head_width=8, head_depth=1, backface_head=True))
    _, g_b, _, b = jax.jit(NETWORK_BACKFACE_FIELD.medial_and_bdf)(bdf_params, x)
    grad_b = jax.jit(jax.vmap(jax.grad(lambda p: network.apply(bdf_params, p).sdf)))(x)
    np.testing.assert_allclose(np.asarray(g_b), np.asarray(grad_b), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(b), np.asarray(network.apply(bdf_params, x).backface), rtol=1e-6, atol=1e-7)


def test_a_network_field_outside_its_sample_box_has_only_the_distance_ball(random_tiny_network):
    """Outside the box the samples were drawn from, M is |Φ| (a medial step is a sphere step there); inside it
    and for Φ and ∇Φ everywhere the field is the network's, on the point, batch, split and combined paths."""
    from dmf.fields.field import field_from_network
    from dmf.model import network

    params = random_tiny_network
    def close(actual, desired):  # two compiled programs: equal to float32 rounding
        np.testing.assert_allclose(np.asarray(actual), np.asarray(desired), rtol=1e-6, atol=1e-7)

    box = (np.array([-0.5, -0.4, -0.3]), np.array([0.5, 0.4, 0.3]))
    boxed, plain = field_from_network(params, box), field_from_network(params)
    assert field_from_network(params, (box[0].copy(), box[1].copy())) is boxed  # equal boxes: one jit trace
    x = jax.random.uniform(jax.random.PRNGKey(4), (400, 3), minval=-1.0, maxval=1.0)
    inside = np.all((np.asarray(x) >= box[0]) & (np.asarray(x) <= box[1]), axis=1)
    assert 20 < inside.sum() < 380
    phi, g, m = jax.jit(plain.medial)(params, x)
    phi_b, g_b, m_b = jax.jit(boxed.medial)(params, x)
    close(np.asarray(phi_b), np.asarray(phi))
    close(np.asarray(g_b), np.asarray(g))
    close(np.asarray(m_b)[inside], np.asarray(m)[inside])
    close(np.asarray(m_b)[~inside], np.abs(np.asarray(phi))[~inside])
    assert np.any(np.asarray(m)[~inside] > np.abs(np.asarray(phi))[~inside] + 1e-3)  # the box changed something
    outside_point = int(np.flatnonzero(~inside)[0])
    phi_1, _, m_1 = jax.jit(boxed.medial)(params, x[outside_point])  # one point: another program, another rounding
    assert float(m_1) == abs(float(phi_1)) and float(phi_1) == pytest.approx(float(phi[outside_point]), rel=1e-5)
    _, _, m_split, _ = jax.jit(boxed.medial_outside)(params, x)
    close(np.asarray(m_split), np.where(inside, np.asarray(network.apply(params, x).medial_outer),
                                                                np.abs(np.asarray(phi))))
    bdf_params = network.init(jax.random.PRNGKey(2), network.NetworkConfig(
        fourier_features=4, width=16, depth=1, head_width=8, head_depth=1, backface_head=True))
    phi_c, _, m_c, b_c = jax.jit(field_from_network(bdf_params, box).medial_and_bdf)(bdf_params, x)
    _, _, m_full, b_full = jax.jit(field_from_network(bdf_params).medial_and_bdf)(bdf_params, x)
    close(np.asarray(b_c), np.asarray(b_full))
    close(np.asarray(m_c), np.where(inside, np.asarray(m_full), np.abs(np.asarray(phi_c))))


def test_a_loaded_model_is_traced_with_its_sample_box(tiny_model):
    """`dmf render`/`trace`/`compare` load a model as its field within the recorded bounds ± box_pad."""
    import json

    from dmf.apps.sources import load_field_source

    model, _ = tiny_model
    config = json.loads((model / "config.json").read_text())
    pad = config["train"]["box_pad"]
    source = load_field_source(model=str(model))
    lo, hi = (np.asarray(b) for b in source.bounds)
    corner_in, corner_out = jnp.asarray(hi + 0.9 * pad, jnp.float32), jnp.asarray(hi + 1.1 * pad, jnp.float32)
    for point, expect_network in ((corner_in, True), (corner_out, False)):
        phi, _, m = source.field.medial(source.params, point)
        from dmf.model import network
        m_network = network.signed_medial(network.apply(source.params, point))
        assert float(m) == pytest.approx(float(m_network) if expect_network else abs(float(phi)), rel=1e-6)
