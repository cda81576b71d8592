"""A trained model's fields at mesh-coordinate points (the `dmf fields MODEL_DIR` case)."""
from __future__ import annotations

import numpy as np

CHUNK = 1 << 14


def model_fields(directory, points: np.ndarray) -> dict[str, np.ndarray]:
    """sdf, grad, closest, medial, medial_center in the mesh's units; bdf only if the model has one."""
    import jax
    import jax.numpy as jnp

    from dmf import network
    from dmf.model_io import load_model, load_normalization

    params, config = load_model(directory)
    norm = load_normalization(config)

    @jax.jit
    def evaluate(x):
        value, grad = network.sdf_and_gradient(params, x)
        m = network.medial(params, x)
        return value, grad, m, network.medial_center_from(x, value, grad, m)

    q = norm.to_normalized(points).astype(np.float32)
    n = len(q)
    pad = (-n) % CHUNK if n > CHUNK else 0
    q = np.concatenate([q, np.zeros((pad, q.shape[1]), np.float32)])
    parts = [jax.device_get(evaluate(jnp.asarray(q[s : s + min(CHUNK, len(q))]))) for s in range(0, len(q), CHUNK)]
    value, grad, m, center = (np.concatenate([np.asarray(p[i], np.float64) for p in parts])[:n] for i in range(4))
    unit = grad / np.maximum(np.linalg.norm(grad, axis=1, keepdims=True), 1e-12)
    return {
        "sdf": norm.length_to_mesh(value),
        "grad": grad,  # ∇Φ is scale-invariant: a distance gradient has no units
        "closest": norm.to_mesh(q[:n] - value[:, None] * unit),
        "medial": norm.length_to_mesh(m),
        "medial_center": norm.to_mesh(center),
    }
