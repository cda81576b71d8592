"""Ambient occlusion of whole views and models at the numpy edge: what `dmf ao`, the MFAO experiment and
the MFAO benchmark run on top of the field functions of `dmf.apps.ambient_occlusion`.

    model = load_model_and_mesh(model_dir, mesh_path)              # the network and its exact mesh, one frame
    medial_at, normal_at = field_medial_numpy(model.field, model.params)   # for `ambient_occlusion.calibrate`
    images = ao_images(model.field, model.params, model.exact, camera, constants, key)
"""
from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dmf import fields
from dmf.apps.ambient_occlusion import AOConstants, mfao, mfao_at, reference_ao, ssao
from dmf.chunking import map_chunked
from dmf.errors import DmfInputError
from dmf.geometry.exact import ExactMesh
from dmf.geometry.mesh import Normalization, load_mesh, normalize_mesh
from dmf.model.model_io import load_model, load_normalization
from dmf.render.camera import camera_rays
from dmf.render.tracers import Tracer, trace_chunked


class ModelAndMesh(NamedTuple):
    """A trained 3D model and its exact mesh, both in the model's normalised frame."""

    field: fields.Field
    params: Any
    exact: ExactMesh
    normalization: Normalization


def load_model_and_mesh(model_dir, mesh_path) -> ModelAndMesh:
    """The network field of MODEL_DIR and MESH normalised by the model's normalisation (the training mesh's)."""
    params, config = load_model(model_dir)
    if int(config.get("dim", 3)) != 3:
        raise DmfInputError(f"{model_dir}: ambient occlusion needs a 3D model")
    norm = load_normalization(config)
    mesh, _ = normalize_mesh(load_mesh(mesh_path), norm)
    # Looked up on the module at call time, so that a test can stand an analytic field in for the network.
    return ModelAndMesh(fields.field_from_network(), params, ExactMesh(mesh), norm)


def field_medial_numpy(field, params, chunk: int = 16384):
    """(M at points, unit normals at points) of a `dmf.fields.Field`, as batched numpy functions."""
    med = jax.jit(lambda x: field.medial(params, x)[2])
    nrm = jax.jit(lambda x: field.normal(params, x))

    def run(fn, x):
        # A chunk no longer than the query, so that a small query computes no padding rows.
        return map_chunked(fn, x, min(chunk, max(len(x), 1)), pad="zero")

    return (lambda x: run(med, x).astype(np.float64)), (lambda x: run(nrm, x).astype(np.float64))


# Module-level jits (field and tracer are static pytrees): repeated views and calls share one compile.
_trace_jit = jax.jit(trace_chunked, static_argnames=("chunk_size",))
_mfao_jit = jax.jit(mfao_at)


def ao_images(field, params, exact, camera, constants: AOConstants, key, samples: int = 256,
              ssao_radius: float = 0.1, exact_mfao: bool = False, chunk: int = 16384) -> dict[str, np.ndarray]:
    """One view, in the field's (normalised) frame: the field traced by sphere tracing gives the MFAO and
    SSAO images; the exact mesh (the same frame) traced by libigl gives the embree reference. With
    `exact_mfao`, also MFAO with the mesh's ground-truth medial field at the reference hits.
    `mask` is where both surfaces were hit."""
    h, w = camera.height, camera.width
    origins, directions = camera_rays(camera)
    dist = float(np.linalg.norm(np.asarray(camera.eye)))
    tracer = Tracer("sphere", epsilon=1e-4, t_max=dist + 2.0, max_iterations=128)
    res = _trace_jit(field, params, origins, directions, tracer, chunk_size=min(chunk, h * w))
    hit = np.asarray(res.hit).reshape(h, w)
    pos = np.asarray(res.position).reshape(h, w, 3)
    nrm = np.asarray(res.normal).reshape(h, w, 3)
    mf = np.asarray(_mfao_jit(field, params, jnp.asarray(pos.reshape(-1, 3)), jnp.asarray(nrm.reshape(-1, 3)),
                              constants=constants)).reshape(h, w)
    mf = np.where(hit, mf, 0.0)
    ss = np.asarray(ssao(jnp.asarray(pos, jnp.float32), jnp.asarray(nrm, jnp.float32), jnp.asarray(hit), camera, key,
                         radius=ssao_radius))
    o, d = np.asarray(origins, np.float64), np.asarray(directions, np.float64)
    t, mesh_hit, face = exact.ray_first_hit(o, d)
    ref_pos = o + np.where(mesh_hit, t, 0.0)[:, None] * d
    ref = np.zeros(h * w)
    ref[mesh_hit] = reference_ao(exact, ref_pos[mesh_hit], face[mesh_hit], samples)
    out = {"hit": hit, "position": pos, "normal": nrm, "mfao": mf, "ssao": np.where(hit, ss, 0.0),
           "reference": ref.reshape(h, w), "mesh_hit": mesh_hit.reshape(h, w),
           "reference_position": ref_pos.reshape(h, w, 3), "mask": hit & mesh_hit.reshape(h, w)}
    if exact_mfao:
        n_face = exact.face_normals[face[mesh_hit]]
        m, _, _ = exact.medial_field(ref_pos[mesh_hit] + constants.epsilon * n_face)
        ex = np.zeros(h * w)
        ex[mesh_hit] = np.asarray(mfao(jnp.asarray(np.minimum(m, 1e6), jnp.float32), constants.a, constants.p,
                                       constants.bias, constants.floor))
        out["mfao_exact"] = ex.reshape(h, w)
    return out


__all__ = ["ModelAndMesh", "load_model_and_mesh", "field_medial_numpy", "ao_images"]
