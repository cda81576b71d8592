"""Ambient occlusion of whole views and models at the numpy edge: what `dmf ao`, the MFAO experiment and
the MFAO benchmark run on top of the field functions of `dmf.apps.ambient_occlusion`.

    model = load_model_and_mesh(model_dir, mesh_path)              # the network and its exact mesh, one frame
    medial_at, normal_at = field_medial_numpy(model.field, model.params)   # for `ambient_occlusion.calibrate`
    images = ao_images(model.field, model.params, model.exact, camera, constants, key)
"""
from __future__ import annotations

import pathlib
import sys
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dmf import fields
from dmf.apps import ambient_occlusion
from dmf.apps.ambient_occlusion import AOConstants, mfao, mfao_at, reference_ao, ssao
from dmf.chunking import map_chunked
from dmf.errors import DmfInputError
from dmf.geometry import MeshGeometry
from dmf.geometry.exact import ExactMesh
from dmf.geometry.mesh import Normalization, load_mesh, normalize_mesh
from dmf.model.model_io import ModelConfig, load_model, load_normalization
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
    if ModelConfig.from_dict(config).dim != 3:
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


# `dmf train`'s end-of-training calibration: ~10 s for the quick preset's net on a 1k-face torus on a 2-core CPU
# at load 6-8 (the fit 4.8 s of it, mostly its JAX compile); `dmf ao calibrate` refits with 4096 x 256.
TRAINED_POINTS, TRAINED_RAYS = 2048, 128


def calibrate_trained_model(out: pathlib.Path, params, geometry, seed: int, points: int = TRAINED_POINTS,
                            rays: int = TRAINED_RAYS) -> bool:
    """Fit the MFAO constants of a just-trained network against embree AO on its training mesh and store them
    as out/ao.json (atomically); whether it did. Run after the model is saved, so that an interrupted
    calibration leaves a whole model.

    Skipped (the model keeps the default constants) without a mesh: a silhouette has no AO, and an analytic
    scene has no triangles to ray-trace the reference on. A failure is one warning line, never a failed run:
    the model is already written and usable. Ctrl-C / SIGTERM still interrupt (they are not Exceptions)."""
    if not isinstance(geometry, MeshGeometry):
        return False
    print(f"dmf train: calibrating MFAO against embree AO at {points} surface points ({rays} rays each) "
          f"-> {out / ambient_occlusion.AO_FILE}", file=sys.stderr)
    try:
        # Looked up on the modules at call time, so that a test can stand in for the network or the fit.
        medial_at, normal_at = field_medial_numpy(fields.field_from_network(), params)
        constants, report = ambient_occlusion.calibrate_on_mesh(medial_at, normal_at, geometry.exact, points, rays,
                                                                seed)
        report["mesh"] = geometry.path
        ambient_occlusion.save_constants(out, constants, report)
    except Exception as e:  # noqa: BLE001 - any failure: the model stands, with the defaults
        reason = (str(e).strip().splitlines() or [""])[0]  # one line, whatever the exception says
        print(f"dmf train: warning: MFAO calibration failed ({type(e).__name__}: {reason}); {out} uses the default AO "
              f"constants ('dmf ao calibrate' retries)", file=sys.stderr)
        return False
    return True


__all__ = ["ModelAndMesh", "TRAINED_POINTS", "TRAINED_RAYS", "ao_images", "calibrate_trained_model",
           "field_medial_numpy", "load_model_and_mesh"]
