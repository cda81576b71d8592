"""`dmf demo`: the main job on a built-in shape, with no file argument.

A posed torus mesh (built in code) is the source. The demo computes its exact fields on a slice
through the tube — signed distance, medial field and backface distance — checks them against the
torus's closed forms, writes the slice as EXR (channels by name) with a PNG figure, and prints a summary.
"""
from __future__ import annotations

import pathlib
import time

import numpy as np

from dmf.atomic import atomic_path, save_json

MAJOR, MINOR = 1.0, 0.35


def register(sub) -> None:
    p = sub.add_parser("demo", help="run the main job on a built-in shape (no arguments needed)")
    p.add_argument("--out", default="demo_out", help="output folder (default demo_out)")
    p.add_argument("--res", type=int, default=96, help="slice resolution (default 96)")
    p.set_defaults(func=run)


def builtin_torus():
    import trimesh

    from dmf.mesh import Mesh

    tm = trimesh.creation.torus(major_radius=MAJOR, minor_radius=MINOR, major_sections=128, minor_sections=48)
    return Mesh(np.asarray(tm.vertices), np.asarray(tm.faces))


def closed_form_torus(x: np.ndarray):
    """sdf and M (interior M⁻ = r; exterior M⁺ on spokes towards the axis, else inf) of the smooth torus."""
    rho = np.hypot(x[:, 0], x[:, 1])
    q = np.stack([rho - MAJOR, x[:, 2]], axis=1)
    d = np.linalg.norm(q, axis=1)
    sdf = d - MINOR
    u = q / np.maximum(d, 1e-12)[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        m_out = np.where(u[:, 0] < -1e-9, (MAJOR + MINOR * u[:, 0]) / -u[:, 0], np.inf)
    return sdf, np.where(sdf < 0, MINOR, m_out)


def run(args) -> int:
    from tqdm import tqdm

    from dmf.errors import DmfInputError
    from dmf.exact import ExactMesh
    from dmf.exr import write_exr

    if args.res < 8 or args.res > 2048:
        raise DmfInputError(f"--res must be within 8..2048, got {args.res}")
    out = pathlib.Path(args.out)
    mesh = builtin_torus()
    exact = ExactMesh(mesh)
    # The x-z half-plane slice cuts the tube in two discs: interior, hole and outside are all on it.
    n = args.res
    xs = np.linspace(-1.6, 1.6, n)
    zs = np.linspace(-0.8, 0.8, n // 2)
    X, Z = np.meshgrid(xs, zs[::-1])
    pts = np.stack([X.ravel(), np.zeros(X.size), Z.ravel()], axis=1)

    t0 = time.perf_counter()
    sdf, _, _ = exact.signed_distance(pts)
    t_sdf = time.perf_counter() - t0
    t0 = time.perf_counter()
    with tqdm(total=len(pts), desc="medial field", unit="pt") as bar:
        medial, _, _ = exact.medial_field(pts, progress=bar.update)
    t_medial = time.perf_counter() - t0
    t0 = time.perf_counter()
    bdf = exact.backface_distance(pts, sdf=sdf)
    t_bdf = time.perf_counter() - t0

    sdf_true, m_true = closed_form_torus(pts)
    inside = sdf < -0.01
    steep_out = (sdf > 0.01) & np.isfinite(m_true) & (m_true < 1.1)
    summary = {
        "shape": f"torus R={MAJOR} r={MINOR}, {len(mesh.faces)} faces (built in code)",
        "slice": {"plane": "y = 0", "resolution": [int(X.shape[1]), int(X.shape[0])]},
        "sdf_max_error_vs_closed_form": float(np.max(np.abs(sdf - sdf_true))),
        "medial_inner_p95_error": float(np.percentile(np.abs(medial[inside] - MINOR), 95)),
        "medial_outer_median_error_steep_spokes": float(np.median(np.abs(medial[steep_out] - m_true[steep_out]))),
        "bdf_ge_sdf_outside": bool(np.all(bdf[sdf > 0] >= sdf[sdf > 0] - 1e-12)),
        "bdf_eq_sdf_inside": bool(np.array_equal(bdf[sdf < 0], sdf[sdf < 0])),
        "seconds": {"sdf": t_sdf, "medial": t_medial, "bdf": t_bdf},
        "points": int(len(pts)),
    }
    img = lambda a: a.reshape(X.shape)
    finite_m = np.where(np.isfinite(medial), medial, -1.0)  # EXR viewers choke on inf; -1 marks unbounded
    write_exr(
        out / "slice.exr",
        {"sdf": img(sdf), "medial": img(finite_m), "bdf": img(bdf), "P.X": X, "P.Z": Z},
        metadata={"source": summary["shape"], "slice": "y=0", "note": "medial = -1 where the spoke is unbounded"},
    )
    _plot(out / "slice.png", X, Z, img(sdf), img(medial), img(bdf))
    save_json(out / "summary.json", summary)
    print(f"dmf demo: exact fields of a {summary['shape']} on a {X.shape[1]}x{X.shape[0]} slice")
    print(f"  sdf max error vs closed form      {summary['sdf_max_error_vs_closed_form']:.2e}")
    print(f"  interior M p95 error (M⁻ = r)      {summary['medial_inner_p95_error']:.2e}")
    print(f"  exterior M median error (to axis)  {summary['medial_outer_median_error_steep_spokes']:.2e}")
    print(f"  BDF = SDF inside, BDF >= SDF outside: {summary['bdf_eq_sdf_inside'] and summary['bdf_ge_sdf_outside']}")
    print(f"  times: sdf {t_sdf:.2f}s, medial {t_medial:.2f}s, bdf {t_bdf:.2f}s")
    print(f"  wrote {out / 'slice.exr'}, {out / 'slice.png'}, {out / 'summary.json'}")
    return 0


def _plot(path, X, Z, sdf, medial, bdf):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.2), constrained_layout=True)
    extent = (X.min(), X.max(), Z.min(), Z.max())
    m = np.where(np.isfinite(medial), medial, np.nan)
    for ax, data, title, cmap in (
        (axes[0], sdf, "signed distance Φ", "RdBu_r"),
        (axes[1], m, "medial field M (white: unbounded)", "viridis"),
        (axes[2], bdf - sdf, "b − Φ: the backface step's gain", "magma"),
    ):
        if cmap == "RdBu_r":
            kw = {"vmin": -np.nanmax(np.abs(data)), "vmax": np.nanmax(np.abs(data))}
        else:
            kw = {"vmin": 0.0, "vmax": 1.5 if cmap == "viridis" else float(np.nanmax(data))}
        im = ax.imshow(data, extent=extent, cmap=cmap, **kw)
        ax.contour(X, Z, sdf, levels=[0], colors="k", linewidths=0.8)
        ax.set_title(title)
        ax.set_xlabel("x")
        fig.colorbar(im, ax=ax, shrink=0.85)
    axes[0].set_ylabel("z")
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
