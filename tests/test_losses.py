"""dmf.model.losses on analytic fields (exact sphere and torus SDFs with their closed-form medial fields), the weighted
total over a Batch, and the weights' dict round trip."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dmf.errors import DmfInputError
from dmf.model import losses, network

R_SPHERE = 0.4
R_MAJOR, R_TUBE = 0.35, 0.1


def sphere_sdf(x):
    return jnp.linalg.norm(x, axis=-1) - R_SPHERE


def torus_sdf(x):
    q = jnp.linalg.norm(x[..., :2], axis=-1) - R_MAJOR
    return jnp.sqrt(q**2 + x[..., 2] ** 2) - R_TUBE


def grad_of(fn, x):
    return jax.vmap(jax.grad(lambda p: fn(p)))(x)


def inside_torus_points(key, n):
    k1, k2, k3 = jax.random.split(key, 3)
    theta = jax.random.uniform(k1, (n,), minval=0.0, maxval=2 * jnp.pi)
    phi = jax.random.uniform(k2, (n,), minval=0.0, maxval=2 * jnp.pi)
    # radii in [0.2, 0.9]·r: away from the medial circle (where ∇Φ is undefined) and from the surface
    rho = R_TUBE * jax.random.uniform(k3, (n,), minval=0.2, maxval=0.9)
    ring = R_MAJOR + rho * jnp.cos(phi)
    return jnp.stack([ring * jnp.cos(theta), ring * jnp.sin(theta), rho * jnp.sin(phi)], axis=-1)


def medial_terms(sdf_fn, m_fn, x):
    phi = sdf_fn(x)
    g = grad_of(sdf_fn, x)
    m = m_fn(x)
    gm = grad_of(m_fn, x)
    return (losses.maximality(m, phi), losses.inscription(sdf_fn, x, phi, g, m),
            losses.orthogonality(gm, g, normalised=False))


def test_sphere_exact_medial_field_has_zero_medial_losses(key):
    x = jax.random.uniform(key, (512, 3), minval=-0.2, maxval=0.2)
    x = x[jnp.linalg.norm(x, axis=-1) > 0.02]  # ∇Φ is undefined at the centre
    m_fn = lambda p: jnp.full(p.shape[:-1], R_SPHERE)  # noqa: E731  M⁻ = R
    for term in medial_terms(sphere_sdf, m_fn, x):
        assert float(term) < 1e-10
    g = grad_of(sphere_sdf, x)
    assert float(losses.eikonal(g, g)) < 1e-10
    assert float(losses.curvature(losses.hessian_times_gradient(sphere_sdf, x))) < 1e-5  # straight spokes


def test_torus_exact_medial_field_has_zero_medial_losses(key):
    x = inside_torus_points(key, 512)
    m_fn = lambda p: jnp.full(p.shape[:-1], R_TUBE)  # noqa: E731  M⁻ = tube radius
    for term in medial_terms(torus_sdf, m_fn, x):
        assert float(term) < 1e-10


def test_torus_inscription_grows_with_offset_and_gradient_points_back(key):
    x = inside_torus_points(key, 512)
    phi, g = torus_sdf(x), grad_of(torus_sdf, x)

    def inscription_at(delta):
        m = jnp.full(x.shape[:-1], R_TUBE) + delta
        return losses.inscription(torus_sdf, x, phi, g, m)

    for delta in (0.01, 0.02):
        # The centre lands δ beyond the medial circle, where |Φ| = r − δ: the term is (2δ)².
        np.testing.assert_allclose(float(inscription_at(delta)), (2 * delta) ** 2, rtol=1e-3)
        assert float(jax.grad(inscription_at)(jnp.float32(delta))) > 0
    # A too-small M is self-consistent for inscription (the centre stops short of the axis at distance
    # r − |δ| = M): that is what the maximality term is for.
    assert float(inscription_at(jnp.float32(-0.01))) < 1e-8


def test_torus_maximality_positive_when_m_too_small_and_gradient_points_back(key):
    x = inside_torus_points(key, 512)
    phi = torus_sdf(x)

    def maximality_at(scale):
        return losses.maximality(jnp.full(x.shape[:-1], R_TUBE) * scale, phi)

    assert float(maximality_at(jnp.float32(1.0))) == 0.0
    assert float(maximality_at(jnp.float32(0.5))) > 1e-5
    assert float(jax.grad(maximality_at)(jnp.float32(0.5))) < 0  # increasing M (towards the truth) lowers it


@pytest.mark.parametrize("normalised", [False, True])
def test_torus_orthogonality_positive_when_m_varies_along_spokes(key, normalised):
    x = inside_torus_points(key, 512)
    g = grad_of(torus_sdf, x)

    def ortho_at(a):
        m_fn = lambda p: R_TUBE + a * jnp.abs(torus_sdf(p))  # noqa: E731  varies along the spoke unless a = 0
        return losses.orthogonality(grad_of(m_fn, x), g, normalised=normalised)

    assert float(ortho_at(jnp.float32(0.0))) < 1e-12
    value = float(ortho_at(jnp.float32(0.3)))
    assert value > 1e-3
    if not normalised:
        np.testing.assert_allclose(value, 0.09, rtol=1e-3)  # ∇M·∇Φ = a·sign(Φ)·‖∇Φ‖² = −a
    assert float(jax.grad(ortho_at)(jnp.float32(0.3))) > 0
    assert float(jax.grad(ortho_at)(jnp.float32(-0.3))) < 0


def test_sdf_terms_on_exact_sphere(key):
    u = jax.random.normal(key, (256, 3))
    n = u / jnp.linalg.norm(u, axis=-1, keepdims=True)
    xs = R_SPHERE * n
    assert float(losses.zero_set_sdf(sphere_sdf(xs))) < 1e-12
    assert float(losses.zero_set_gradient(grad_of(sphere_sdf, xs), n)) < 1e-10
    xv = xs * 1.5
    assert float(losses.volume_sdf(sphere_sdf(xv), jnp.full((256,), 0.5 * R_SPHERE))) < 1e-12
    np.testing.assert_allclose(float(losses.surface_regulariser(jnp.zeros(4))), 1.0)
    np.testing.assert_allclose(float(losses.eikonal(2 * n, n)), 1.0, rtol=1e-5)
    np.testing.assert_allclose(float(losses.gradient_head(2 * n, n)), 1.0, rtol=1e-5)


def test_medial_supervision_masks_and_relative_error():
    pred = jnp.array([1.0, 2.0, 3.0])
    target = jnp.array([1.0, 1.0, 1.0])
    mask = jnp.array([True, True, False])
    np.testing.assert_allclose(float(losses.medial_supervision(pred, target, mask, None)), 0.5)
    # log-space error: log((2 + 1) / (1 + 1))² / 2 over the two unmasked points
    np.testing.assert_allclose(float(losses.medial_supervision(pred, target, mask, 1.0)), 0.5 * np.log(1.5) ** 2,
                               rtol=1e-6)
    np.testing.assert_allclose(float(losses.medial_supervision(pred, target, jnp.zeros(3, bool), None)), 0.0)


def test_relative_medial_supervision_does_not_reward_shrinking():
    """The relative error must be symmetric in the ratio: over- and under-shooting by the same factor cost
    the same, and the best constant for targets spanning two decades lies between them (an error divided
    by the target is minimised near the smallest target — the collapse of M⁺ it replaced)."""
    s = 0.3
    mask = jnp.ones(1, bool)
    t = jnp.array([1.0])
    over = losses.medial_supervision(jnp.array([2.0 * (1.0 + s) - s]), t, mask, s)
    under = losses.medial_supervision(jnp.array([0.5 * (1.0 + s) - s]), t, mask, s)
    np.testing.assert_allclose(float(over), float(under), rtol=1e-5)
    targets = jnp.array([0.05, 0.2, 1.0, 3.0])
    consts = jnp.linspace(0.0, 3.0, 3001)
    costs = jax.vmap(lambda c: losses.medial_supervision(jnp.full(4, c), targets, jnp.ones(4, bool), s))(consts)
    best = float(consts[int(jnp.argmin(costs))])
    geometric = float(np.exp(np.mean(np.log(np.asarray(targets) + s))) - s)
    assert abs(best - geometric) < 2e-3 and best > 0.4


def test_backface_supervision_masks_inside_caps_infinity_and_weighs_overshoot():
    cap = jnp.float32(2.0)
    s = losses.BACKFACE_RELATIVE_SCALE
    sdf = jnp.array([-0.5, 0.1, 0.2])
    target = jnp.array([-0.5, 0.4, jnp.inf])  # inside: b* = Φ*; the last point has no backface
    exact = jnp.array([123.0, 0.4, 2.2])  # inside ignored; the infinite target is capped at Φ* + cap
    assert float(losses.backface_supervision(exact, target, sdf, cap)) == 0.0
    ratio = 1.5
    over = losses.backface_supervision(jnp.array([0.0, ratio * (0.4 + s) - s, 2.2]), target, sdf, cap)
    under = losses.backface_supervision(jnp.array([0.0, (0.4 + s) / ratio - s, 2.2]), target, sdf, cap)
    np.testing.assert_allclose(float(over), losses.BACKFACE_OVERSHOOT_WEIGHT * float(under), rtol=1e-5)
    np.testing.assert_allclose(float(under), np.log(ratio) ** 2 / 2, rtol=1e-5)  # mean over the 2 outside points
    # Inside targets below −s would make log's argument negative: masked values must not reach the gradient.
    grad = jax.grad(lambda b: losses.backface_supervision(b, target, sdf, cap))(jnp.array([-0.4, 0.3, 1.0]))
    assert np.all(np.isfinite(np.asarray(grad))) and float(grad[0]) == 0.0


def _batch(ks, n):
    return losses.Batch(
        surface=jax.random.normal(ks[0], (n, 3)) * 0.3, normals=jnp.tile(jnp.eye(3)[:1], (n, 1)),
        volume=jax.random.normal(ks[1], (n, 3)) * 0.3, volume_sdf=jnp.zeros(n),
        medial=jax.random.normal(ks[2], (n, 3)) * 0.3, medial_target=jnp.full((n,), 0.2),
        medial_inside=jnp.arange(n) % 2 == 0, medial_valid=jnp.ones(n, bool),
        curvature=jax.random.normal(ks[3], (8, 3)) * 0.3,
    )


@pytest.mark.slow  # 11-19 s cold: the fast tier must stay under 6 minutes with the install
def test_total_loss_is_the_weighted_sum_of_its_terms(key):
    cfg = network.NetworkConfig(dim=3, fourier_features=4, fourier_sigma=1.0, fourier_amplitude=1.0, width=16,
                                depth=2, head_width=8, head_depth=1, backface_head=True)
    params = network.init(key, cfg)
    ks = jax.random.split(key, 4)
    n = 32
    volume_sdf = jnp.linspace(-0.2, 0.3, n)
    batch = _batch(ks, n)._replace(volume_sdf=volume_sdf, volume_bdf=volume_sdf + 0.1)
    weights = losses.LossWeights(volume_sdf=3.0, medial_inner=2.0, medial_outer=5.0, backface=4.0)
    progress = jnp.float32(0.25)
    total, terms = jax.jit(lambda p, b: losses.total_loss(p, b, weights, progress))(params, batch)
    assert set(terms) == set(losses.TERMS)
    expected = sum(float(v) * (float(losses.curvature_weight(weights.curvature, progress)) if k == "curvature"
                               else getattr(weights, k)) for k, v in terms.items())
    np.testing.assert_allclose(float(total), expected, rtol=1e-5)
    # zero weights drop terms
    _, few = losses.total_loss(params, batch, losses.LossWeights(inscription=0.0, orthogonality=0.0, curvature=0.0), progress)
    assert "inscription" not in few and "orthogonality" not in few and "curvature" not in few
    np.testing.assert_allclose(float(losses.curvature_weight(1.0, jnp.float32(0.0))), 0.1, rtol=1e-6)
    np.testing.assert_allclose(float(losses.curvature_weight(1.0, jnp.float32(1.0))), 1e-5, rtol=1e-5)


def test_batch_is_a_pytree_with_an_optional_curvature_field(key):
    cfg = network.NetworkConfig(dim=3, fourier_features=0, width=8, depth=1, head_width=4, head_depth=1)
    params = network.init(key, cfg)
    batch = _batch(jax.random.split(key, 4), 16)._replace(curvature=None)
    # None is an empty subtree (the curvature points here, and the BDF targets, unweighted)
    assert len(jax.tree_util.tree_leaves(batch)) == len(losses.Batch._fields) - 2
    doubled = jax.tree_util.tree_map(lambda a: a, batch)
    assert isinstance(doubled, losses.Batch) and doubled.curvature is None
    weights = losses.LossWeights(curvature=0.0)
    terms = jax.jit(lambda p, b: losses.loss_terms(p, b, weights))(params, batch)
    assert "curvature" not in terms and "zero_set_sdf" in terms
    with pytest.raises(ValueError, match="no curvature points"):
        losses.loss_terms(params, batch, losses.LossWeights(curvature=1.0))


def test_loss_weights_dict_round_trip_rejects_unknown_keys():
    w = losses.LossWeights(volume_sdf=3.0, orthogonality_normalised=False)
    assert losses.LossWeights.from_dict(w.as_dict()) == w
    assert losses.LossWeights.from_dict({"eikonal": 2.0}) == losses.LossWeights(eikonal=2.0)
    with pytest.raises(DmfInputError, match="loss weights: unknown keys 'eikonall'"):
        losses.LossWeights.from_dict({**w.as_dict(), "eikonall": 1.0})
