"""`dmf fields SOURCE --points P.npy --out F.npz [--cap C]`: ground truth (or a trained field) at the user's points.

SOURCE is a mesh file, an analytic scene name, or a trained model directory. Points and every output
are in the source's own coordinates and units.
"""
from __future__ import annotations

import pathlib

import numpy as np

from dmf.atomic import check_output_file, save_npz
from dmf.errors import DmfInputError

# Rows per slice of the host-side post-processing of a model's fields (memory, not the numbers).
CLOSEST_SLICE = 1 << 18
# Points per compiled evaluation of a scene's fields (memory, not the numbers).
SCENE_CHUNK = 1 << 18


def register(sub) -> None:
    p = sub.add_parser("fields", help="exact (or learned) fields at points: sdf, closest, medial, medial_center, bdf")
    p.add_argument("source", help="mesh file (.obj .ply .stl .off), analytic scene name, or trained model directory")
    p.add_argument("--points", required=True, help="(N, 3) float .npy in the source's coordinates")
    p.add_argument("--out", required=True, help="output .npz")
    p.add_argument("--cap", type=float, default=np.inf, help="value of M where a spoke never meets the medial axis (default inf)")
    p.add_argument("--all-devices", action="store_true",
                   help="a model's points split over all devices (GPUs, or host devices with XLA_FLAGS="
                        "--xla_force_host_platform_device_count=N)")
    p.set_defaults(func=run)


def mesh_fields(mesh_path: str, points: np.ndarray, cap: float, progress: bool = True) -> dict[str, np.ndarray]:
    """Exact fields of a mesh at points in mesh units (computed in the normalised frame, mapped back)."""
    from tqdm import tqdm

    from dmf.geometry.exact import ExactMesh
    from dmf.geometry.mesh import load_normalized_mesh

    mesh, norm = load_normalized_mesh(mesh_path)
    exact = ExactMesh(mesh)
    q = norm.to_normalized(points)
    sdf, closest, _ = exact.signed_distance(q)
    with tqdm(total=len(q), desc="medial field", unit="pt", disable=not progress, leave=False) as bar:
        medial, center, _ = exact.medial_field(q, progress=bar.update)
    bdf = exact.backface_distance(q, sdf=sdf)
    return {
        "sdf": norm.length_to_mesh(sdf),
        "closest": norm.to_mesh(closest),
        # The cap is applied in mesh units, so that it comes back exactly as the user gave it.
        "medial": np.where(np.isfinite(medial), norm.length_to_mesh(medial), cap),
        "medial_center": np.where(np.isfinite(center), norm.to_mesh(np.where(np.isfinite(center), center, 0.0)), np.inf),
        "bdf": norm.length_to_mesh(bdf),
    }


def model_fields(directory, points: np.ndarray, all_devices: bool = False) -> dict[str, np.ndarray]:
    """A trained model's fields at mesh-coordinate points: the mesh keys (no bdf: networks have none) plus grad;
    with all_devices, the points split over every device of this process."""
    from dmf.model.model_io import fields_at, load_model

    params, config = load_model(directory)
    mesh = None
    if all_devices:
        import jax
        from jax.sharding import Mesh

        mesh = Mesh(np.asarray(jax.local_devices()), ("points",))
    out = fields_at(params, config, points, mesh=mesh)
    # One Newton step onto the learned zero set, in slices into one array so that 10⁷ points never hold the
    # whole-array temporaries (the same values, row by row).
    closest = np.empty(np.broadcast_shapes(points.shape, out["grad"].shape), np.result_type(points, out["sdf"], out["grad"]))
    for s in range(0, len(points), CLOSEST_SLICE):
        grad, sdf = out["grad"][s:s + CLOSEST_SLICE], out["sdf"][s:s + CLOSEST_SLICE]
        unit = grad / np.maximum(np.linalg.norm(grad, axis=1, keepdims=True), 1e-12)
        closest[s:s + CLOSEST_SLICE] = points[s:s + CLOSEST_SLICE] - sdf[:, None] * unit
    out["closest"] = closest
    return out


def scene_fields(name: str, points: np.ndarray, cap: float) -> dict[str, np.ndarray]:
    """Closed-form fields of an analytic scene; medial is NaN where the scene has no closed form.

    Streamed: SCENE_CHUNK points at a time through one compiled program (the last chunk padded), each chunk's
    values written into the preallocated outputs, so memory beyond the outputs and the points stays bounded
    (issue 25: 5·10⁷ points once peaked at 9.6 GB, all the temporaries held at once)."""
    import warnings

    import jax
    import jax.numpy as jnp

    from dmf.geometry import scenes

    scene = scenes.get_scene(name)
    n = len(points)
    if scene.medial is None:
        warnings.warn(f"scene '{name}' has no closed-form medial field; medial and medial_center are NaN")
    out = {"sdf": np.empty(n), "closest": np.empty((n, 3)), "medial": np.empty(n), "medial_center": np.empty((n, 3)),
           "bdf": np.empty(n)}

    @jax.jit
    def values(p):
        sdf, grad = scenes.sdf_and_grad(scene, p)
        medial = scene.medial(p) if scene.medial is not None else jnp.full(p.shape[:1], jnp.nan)
        return sdf, grad, scene.bdf(p), medial

    chunk = max(1, min(SCENE_CHUNK, n))
    for s in range(0, n, chunk):
        part = np.asarray(points[s:s + chunk], np.float64)
        k = len(part)
        x = np.zeros((chunk, 3), np.float32)
        x[:k] = part
        sdf, grad, bdf, medial = (np.asarray(v, np.float64)[:k] for v in values(jnp.asarray(x)))
        unit = grad / np.maximum(np.linalg.norm(grad, axis=1, keepdims=True), 1e-12)
        out["sdf"][s:s + k], out["bdf"][s:s + k] = sdf, bdf
        out["closest"][s:s + k] = part - sdf[:, None] * unit
        if scene.medial is None:
            out["medial"][s:s + k], out["medial_center"][s:s + k] = np.nan, np.nan
            continue
        finite = np.isfinite(medial)
        m = np.where(finite, medial, 0.0)
        # proj_M(x) = x + sign(Φ)·n̂·(M − |Φ|) (docs/algorithms.md §1, eq. 5)
        out["medial_center"][s:s + k] = np.where(finite[:, None],
                                                 part + (np.sign(sdf) * (m - np.abs(sdf)))[:, None] * unit, np.inf)
        out["medial"][s:s + k] = np.where(finite, medial, cap)
    return out


def run(args) -> int:
    # The library (JAX, libigl) is imported here and in the helpers above, not at the top, so that
    # `dmf --help` and argument errors stay instant.
    from dmf.geometry.mesh import MESH_SUFFIXES
    from dmf.inputs import load_points

    check_output_file(args.out, "--out", (".npz",))
    # Written so that nan fails too: it would become the medial value wherever a spoke never meets the axis.
    if not args.cap > 0:
        raise DmfInputError(f"--cap must be positive, got {args.cap}")
    points = load_points(args.points)
    src = pathlib.Path(args.source)
    if src.is_dir():
        out = model_fields(src, points, all_devices=args.all_devices)
    elif args.all_devices:
        raise DmfInputError("--all-devices applies to a trained model directory (mesh and scene fields are exact, "
                            "computed on the host)")
    elif src.suffix.lower() in MESH_SUFFIXES or src.exists():
        out = mesh_fields(str(src), points, args.cap)
    else:
        out = scene_fields(args.source, points, args.cap)
    save_npz(args.out, out)
    print(f"wrote {args.out}: {', '.join(f'{k} {v.shape}' for k, v in out.items())}")
    return 0
