"""dmf.model.samplers: pool indexing, noise, box points; emcee vs rejection on a thin torus."""
import jax
import jax.numpy as jnp
import numpy as np
from scipy import stats

from dmf.model import samplers

R_MAJOR, R_TUBE = 0.4, 0.02
LO, HI = [-0.5] * 3, [0.5] * 3


def torus_sdf(x):
    q = np.hypot(x[:, 0], x[:, 1]) - R_MAJOR
    return np.hypot(q, x[:, 2]) - R_TUBE


def ring(n=200):
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([R_MAJOR * np.cos(t), R_MAJOR * np.sin(t), 0 * t], axis=1)


def test_pool_samplers(key):
    k1, k2, k3 = jax.random.split(key, 3)
    idx = samplers.pool_indices(k1, 10, 1000)
    assert idx.shape == (1000,) and int(idx.min()) >= 0 and int(idx.max()) <= 9
    np.testing.assert_array_equal(np.asarray(idx), np.asarray(samplers.pool_indices(k1, 10, 1000)))
    pts = jnp.zeros((20000, 3), jnp.float32)
    noisy = samplers.perturb(k2, pts, 0.5)
    np.testing.assert_allclose(np.asarray(noisy).std(axis=0), 0.5, rtol=0.03)
    box = samplers.uniform_box(k3, 5000, -0.25, jnp.array([0.1, 0.2, 0.3]))
    assert np.all(np.asarray(box) >= -0.25) and np.all(np.asarray(box) <= np.array([0.1, 0.2, 0.3]))
    np.testing.assert_allclose(np.asarray(box).mean(axis=0), (np.array([0.1, 0.2, 0.3]) - 0.25) / 2, atol=0.02)
    s, n = samplers.surface_batch(k1, jnp.arange(30.0).reshape(10, 3), -jnp.arange(30.0).reshape(10, 3), 7)
    np.testing.assert_array_equal(np.asarray(s), -np.asarray(n))


def test_emcee_inside_matches_rejection_on_thin_torus_and_is_cheaper():
    n = 2000
    rej = samplers.rejection_inside(torus_sdf, n, LO, HI, seed=0)
    em = samplers.emcee_inside_uniform(torus_sdf, n, ring(), LO, HI, seed=0, walkers=200, burn=100, thin=20)
    assert em.points.shape == (n, 3) and np.all(torus_sdf(em.points) < 0)
    # Marginals and the radial coordinate agree in distribution with exact (rejection) samples.
    for a, b in [(rej.points[:, k], em.points[:, k]) for k in range(3)] + [
            (np.hypot(rej.points[:, 0], rej.points[:, 1]), np.hypot(em.points[:, 0], em.points[:, 1]))]:
        assert stats.ks_2samp(a, b).pvalue > 1e-3
    # The torus fills 0.3% of the box: rejection spends ~300 evaluations per point, emcee ~30.
    assert rej.evaluations / n > 200
    assert em.evaluations / n < rej.evaluations / n / 5
    again = samplers.emcee_inside_uniform(torus_sdf, n, ring(), LO, HI, seed=0, walkers=200, burn=100, thin=20)
    np.testing.assert_array_equal(em.points, again.points)


def test_emcee_near_medial_concentrates_on_the_axis():
    def field(x):
        phi = torus_sdf(x)
        # inside, M = r; outside we only keep it finite and far from the axis' value (excess > r)
        m = np.where(phi < 0, R_TUBE, np.abs(phi) + 1.0)
        return phi, m

    res = samplers.emcee_near_medial(field, 1000, ring(), LO, HI, seed=1, width=0.002, walkers=100, burn=100, thin=5)
    phi, m = field(res.points)
    excess = m - np.abs(phi)
    uniform = samplers.rejection_inside(torus_sdf, 1000, LO, HI, seed=2).points
    excess_uniform = R_TUBE - np.abs(torus_sdf(uniform))
    assert np.median(excess) < 0.5 * np.median(excess_uniform)
    assert np.mean(phi < 0) > 0.99
