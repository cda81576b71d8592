"""Oracles for the tracer tests: exact ray intersections with the analytic scenes in float64, and
`reference_trace`, which the tracers' fast paths (the lane pool's split medial step, the hits-only final step,
shadow rays without a final step) are tested against in place of the previous path that issue 23 removed."""
import jax
import jax.numpy as jnp
import numpy as np

from dmf.render.tracers import TraceResult, march

# ---- exact intersections in float64 ------------------------------------------------------------------


def _sphere_roots(o, d, c, r):
    """Smallest t ≥ 0 where the ray meets the sphere (inf if none); |d| = 1."""
    oc = o - c
    b = np.sum(oc * d, -1)
    disc = b * b - (np.sum(oc * oc, -1) - r * r)
    sq = np.sqrt(np.maximum(disc, 0))
    t0, t1 = -b - sq, -b + sq
    t = np.where(t0 >= 0, t0, np.where(t1 >= 0, t1, np.inf))
    return np.where(disc >= 0, t, np.inf)


def exact_sphere(o, d, radius=1.0):
    return _sphere_roots(o, d, np.zeros(3), radius)


def exact_spheres(o, d, radius=0.35, cells=2):
    ks = np.arange(-cells, cells) + 0.5
    centres = np.stack(np.meshgrid(ks, ks, ks, indexing="ij"), -1).reshape(-1, 3)
    return np.min(np.stack([_sphere_roots(o, d, c, radius) for c in centres]), axis=0)


def exact_box(o, d, half=0.5):
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-half - o) / d
        t2 = (half - o) / d
    tn = np.max(np.minimum(t1, t2), -1)
    tf = np.min(np.maximum(t1, t2), -1)
    hit = (tf >= np.maximum(tn, 0))
    return np.where(hit, np.where(tn >= 0, tn, tf), np.inf)


def exact_torus(o, d, R=1.0, r=0.3):
    """Smallest positive real root of (|p|² + R² − r²)² = 4R²(px² + py²), p = o + t·d (around z)."""
    out = np.full(len(o), np.inf)
    for i in range(len(o)):
        oo, dd = o[i], d[i]
        a = 1.0
        b = 2 * oo @ dd
        c = oo @ oo + R * R - r * r
        # (t² + b t + c)² − 4R²((ox + t dx)² + (oy + t dy)²)
        quad = np.polymul([a, b, c], [a, b, c])
        ex = np.polymul([dd[0], oo[0]], [dd[0], oo[0]]) + np.polymul([dd[1], oo[1]], [dd[1], oo[1]])
        poly = quad - np.concatenate([[0, 0], 4 * R * R * ex])
        roots = np.roots(poly)
        real = roots[np.abs(roots.imag) < 1e-7].real
        real = real[real >= 0]
        if len(real):
            out[i] = real.min()
    return out


def exact_sdf64(name, p):
    if name == "sphere":
        return np.linalg.norm(p, axis=-1) - 1.0
    if name == "box":
        q = np.abs(p) - 0.5
        return np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)
    if name == "torus":
        rho = np.hypot(p[..., 0], p[..., 1])
        return np.hypot(rho - 1.0, p[..., 2]) - 0.3
    if name == "spheres":
        c = np.clip(np.floor(p), -2, 1) + 0.5
        return np.linalg.norm(p - c, axis=-1) - 0.35
    raise KeyError(name)


EXACT = {"sphere": exact_sphere, "box": exact_box, "torus": exact_torus, "spheres": exact_spheres}


def random_rays(key, n, bounds, inside_fraction=0.0):
    """Origins on a sphere around the bounds, aimed at random points in the bounds (plus some inside starts)."""
    lo, hi = (np.asarray(b, np.float64) for b in bounds)
    centre, radius = (lo + hi) / 2, np.linalg.norm(hi - lo) / 2
    k1, k2, k3 = jax.random.split(key, 3)
    u = np.asarray(jax.random.normal(k1, (n, 3)), np.float64)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    o = centre + u * radius * 1.3
    target = lo + (hi - lo) * np.asarray(jax.random.uniform(k2, (n, 3)), np.float64) * 1.2 - (hi - lo) * 0.1
    n_in = int(n * inside_fraction)
    if n_in:
        o[:n_in] = lo + (hi - lo) * np.asarray(jax.random.uniform(k3, (n_in, 3)), np.float64)
    d = target - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return o, d


def unambiguous(name, o, d, t_exact, margin=2e-3, t_max=10.0):
    """Drop rays that graze the surface (a miss passing within `margin`, or a hit at a shallow angle), for which
    the hit mask within ε of the silhouette is a matter of float32 rounding, not of the tracer."""
    ts = np.linspace(0, t_max, 4000)
    pts = o[:, None, :] + ts[None, :, None] * d[:, None, :]
    phi = exact_sdf64(name, pts)
    miss = ~np.isfinite(t_exact)
    near = phi.min(1) < margin
    keep = ~(miss & near)
    eps = 1e-5
    hit_p = o + np.where(miss, 0, t_exact)[:, None] * d
    grad = np.stack([(exact_sdf64(name, hit_p + eps * e) - exact_sdf64(name, hit_p - eps * e)) / (2 * eps)
                     for e in np.eye(3)], -1)
    cos = np.abs(np.sum(grad * d, -1)) / np.maximum(np.linalg.norm(grad, axis=-1), 1e-12)
    keep &= miss | (cos > 0.02)
    # Origins closer to the surface than the hit tolerance are ambiguous too.
    keep &= np.abs(exact_sdf64(name, o)) > margin
    return keep


# ---- the reference trace ----------------------------------------------------------------------------

def reference_trace(field, params, o, d, tr):
    """The oracle of the tracers' fast paths: one vmapped while loop per ray over the field's full functions
    (all heads every medial step: no lane pool, no split step), then the Newton step and the normal as plain
    array code on every ray, misses included, with no ordering, groups or lax.cond. Differentiable as `trace`."""
    p_stop = jax.lax.stop_gradient(params)
    o_stop, d_stop = jax.lax.stop_gradient((o, d))
    t, hit, iters = jax.vmap(lambda a, b: march(field, p_stop, a, b, tr.replace(lanes=0)))(o_stop, d_stop)
    t = jnp.where(hit, t, jnp.float32(tr.t_max))
    if tr.refine:
        f, g = field.sdf_and_grad(params, o + t[:, None] * d)
        slope = jax.lax.stop_gradient(jnp.sum(g * d, axis=-1))
        slope = jnp.where(jnp.abs(slope) > 1e-6, slope, jnp.where(slope < 0, -1e-6, 1e-6))
        t = jnp.where(hit, t + jnp.clip(-f / slope, -4.0 * tr.epsilon, 4.0 * tr.epsilon), t)
    position = o + t[:, None] * d
    normal = jnp.where(hit[:, None], field.normal(params, position), 0.0)
    return TraceResult(jnp.where(hit, t, jnp.inf), hit, position, normal, iters)


def assert_lane_pool_equals_loops(field, o, d, tracer):
    """The lane pool (600 lanes, refilled from the ray queue, then shrinking) against one vmapped while loop per
    ray: the same per-ray state machine, so the same hits and iteration counts, and depths to 1e-5."""
    from dmf.render.tracers import trace

    o, d = jnp.asarray(o, jnp.float32), jnp.asarray(d, jnp.float32)
    tr = tracer.replace(epsilon=1e-5, t_max=10.0, max_iterations=300)
    pooled = trace(field, None, o, d, tr.replace(lanes=600))
    looped = trace(field, None, o, d, tr.replace(lanes=0))
    np.testing.assert_array_equal(np.asarray(pooled.hit), np.asarray(looped.hit))
    np.testing.assert_array_equal(np.asarray(pooled.iterations), np.asarray(looped.iterations))
    h = np.asarray(looped.hit)
    assert 0.2 < h.mean() < 0.9
    np.testing.assert_allclose(np.asarray(pooled.t)[h], np.asarray(looped.t)[h], atol=1e-5)


def random_tiny_network_params():
    """A random (untrained) dmf.model.network, its Φ output scaled up to ±0.4 over the box: a wiggly field on
    which rays hit, miss and run out of iterations."""
    from dmf.model import network

    config = network.NetworkConfig(fourier_features=8, fourier_sigma=1.0, width=32, depth=2, head_width=16,
                                   head_depth=1, softplus_beta=20.0)
    params = network.init(jax.random.PRNGKey(3), config)
    heads = dict(params["heads"])
    heads["sdf"] = dict(heads["sdf"], layer_1={k: 20.0 * v for k, v in heads["sdf"]["layer_1"].items()})
    return dict(params, heads=heads)
