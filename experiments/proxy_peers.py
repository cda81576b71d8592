"""The convex-decomposition tools users pick for collision proxies, run as a user would run them, for
`python -m experiments.physics_proxies --peers`: CoACD (`coacd`) and V-HACD (`vhacdx`, which
`trimesh.decomposition.convex_decomposition` calls), both from the optional extra `pip install -e '.[peers]'`.

A budget in floats is met by the tools' own knobs: at most `hulls` convex hulls (CoACD `max_convex_hull` with
merging, V-HACD `maxConvexHulls`) of at most `vertices` vertices each (CoACD `decimate` + `max_ch_vertex`,
V-HACD `maxNumVerticesPerCH`); every other setting is the tool's default (CoACD threshold 0.05). A hull costs
3 floats per vertex plus 3 indices per triangle, and a closed triangulated hull of V vertices has 2V − 4
triangles, so V vertices cost 9V − 12 floats (`hull_vertices_for`).

Each decomposition takes 30–90 s on a 20k-face mesh here, so results are cached on disk by the mesh's sha256
and the settings (npz, allow_pickle=False, written atomically), with the measured wall time.
"""
from __future__ import annotations

import importlib.util
import pathlib
import time
from typing import NamedTuple

import numpy as np
import trimesh

from dmf.atomic import load_npz, save_npz
from dmf.model.training.checkpoints import file_sha256

PEERS = ("CoACD", "V-HACD")
INSTALL_HINT = "the peers are not installed: pip install -e '.[peers]' (CoACD and V-HACD); running ours alone"
# A hull below this many vertices is a tetrahedron or less: no tool is asked for one.
MIN_HULL_VERTICES = 6
# The hull counts tried at each budget: one hull (the decimated convex hull), a few, many.
HULL_COUNTS = (1, 4, 8)


def peers_available() -> bool:
    return all(importlib.util.find_spec(m) is not None for m in ("coacd", "vhacdx"))


class Hulls(NamedTuple):
    parts: list  # [(vertices (V, 3) float64, faces (F, 3) int), ...] as the tool returned them
    seconds: float  # the tool's wall time

    @property
    def floats(self) -> int:
        return int(sum(3 * len(v) + 3 * len(f) for v, f in self.parts))


def hull_vertices_for(budget: int, hulls: int) -> int:
    """The most vertices per hull that keep `hulls` hulls within `budget` floats (9V − 12 floats each)."""
    return (budget // hulls + 12) // 9


def settings_for(budget: int) -> list[tuple[int, int]]:
    """(hulls, vertices per hull) tried at a budget."""
    return [(h, hull_vertices_for(budget, h)) for h in HULL_COUNTS
            if hull_vertices_for(budget, h) >= MIN_HULL_VERTICES]


def _run_tool(tool: str, mesh: trimesh.Trimesh, hulls: int, vertices: int, seed: int) -> list:
    if tool == "CoACD":
        import coacd

        coacd.set_log_level("error")
        out = coacd.run_coacd(coacd.Mesh(np.asarray(mesh.vertices), np.asarray(mesh.faces)), max_convex_hull=hulls,
                              decimate=True, max_ch_vertex=vertices, seed=seed)
    elif tool == "V-HACD":
        import vhacdx

        out = vhacdx.compute_vhacd(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.uint32),
                                   maxConvexHulls=hulls, maxNumVerticesPerCH=vertices)
    else:
        raise ValueError(f"unknown peer {tool!r}")
    return [(np.asarray(v, np.float64), np.asarray(f, np.int64)) for v, f in out]


def decompose(tool: str, mesh_path: pathlib.Path, mesh: trimesh.Trimesh, hulls: int, vertices: int,
              cache: pathlib.Path, seed: int = 0) -> Hulls:
    """The tool's decomposition of the mesh (in the mesh's units), from the cache when it has it."""
    name = f"{file_sha256(mesh_path)[:16]}-{tool.lower()}-h{hulls}-v{vertices}-s{seed}.npz"
    path = pathlib.Path(cache) / name
    if path.is_file():
        data = load_npz(path)
        n = int(data["count"])
        return Hulls([(data[f"v{i}"], data[f"f{i}"]) for i in range(n)], float(data["seconds"]))
    t0 = time.perf_counter()
    parts = _run_tool(tool, mesh, hulls, vertices, seed)
    seconds = time.perf_counter() - t0
    arrays = {"count": np.asarray(len(parts)), "seconds": np.asarray(seconds)}
    for i, (v, f) in enumerate(parts):
        arrays[f"v{i}"], arrays[f"f{i}"] = v, f
    path.parent.mkdir(parents=True, exist_ok=True)
    save_npz(path, arrays)
    return Hulls(parts, seconds)


# ---- the hulls' fields (numpy and libigl: the peers' side is ground truth, not a hot path) -------------

def _convex(v: np.ndarray) -> trimesh.Trimesh:
    # The hull of the returned vertices: the tools' hulls are convex up to round-off, and the plane test
    # below needs outward faces of an exactly convex polytope.
    return trimesh.convex.convex_hull(v)


def hulls_sdf(parts: list, points: np.ndarray) -> np.ndarray:
    """Φ of the union of convex hulls: min over hulls of each hull's signed distance (exact outside the union;
    inside, the depth in the deepest single hull, the bound `dmf.apps.proxies.union_of_spheres_sdf` also gives).
    A hull's signed distance is the libigl point–mesh distance outside and the nearest face plane inside."""
    import igl

    points = np.ascontiguousarray(points, np.float64)
    best = np.full(len(points), np.inf)
    for v, _ in parts:
        hull = _convex(v)
        d2, _, _ = igl.point_mesh_squared_distance(points, np.asarray(hull.vertices, np.float64),
                                                   np.asarray(hull.faces, np.int64))
        plane = (points @ hull.face_normals.T) - np.sum(hull.face_normals * hull.triangles[:, 0], axis=1)[None]
        inside = np.max(plane, axis=1) <= 0
        best = np.minimum(best, np.where(inside, np.max(plane, axis=1), np.sqrt(d2)))
    return best


def hulls_surface_points(parts: list, n: int, seed: int) -> np.ndarray:
    """About n points uniform on the union's surface: on every hull's faces by area, less those strictly inside
    another hull."""
    hulls = [_convex(v) for v, _ in parts]
    areas = np.array([h.area for h in hulls])
    counts = np.maximum(1, np.round(n * areas / areas.sum()).astype(int))
    rng = np.random.default_rng(seed)
    pts = np.concatenate([trimesh.sample.sample_surface(h, int(c), seed=int(rng.integers(2**31)))[0]
                          for h, c in zip(hulls, counts)])
    return pts[hulls_sdf(parts, pts) > -1e-9 * max(1.0, float(np.ptp(pts)))]


# ---- the comparison at matched budgets -------------------------------------------------------------------

BUDGETS = (256, 512, 1024)
QUICK_BUDGETS = (256,)
SURFACE_POINTS = 20000


def spheres_surface_points(centers, radii, n: int, seed: int) -> np.ndarray:
    """About n points uniform on the union of spheres' surface: on every sphere by area, less those strictly
    inside another sphere."""
    from dmf.apps.proxies import union_of_spheres_sdf

    centers, radii = np.asarray(centers, np.float64), np.asarray(radii, np.float64)
    rng = np.random.default_rng(seed)
    counts = np.maximum(1, np.round(n * radii ** 2 / np.sum(radii ** 2)).astype(int))
    dirs = rng.normal(size=(int(counts.sum()), 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    owner = np.repeat(np.arange(len(radii)), counts)
    pts = centers[owner] + radii[owner, None] * dirs
    return pts[union_of_spheres_sdf(centers, radii, pts) > -1e-5 * float(np.max(radii))]


def proxy_metrics(phi_proxy, phi_exact, diagonal: float, surface_points, exact_sdf) -> dict:
    """%MAE and IoU (`dmf.apps.proxies.proxy_error`), coverage = |proxy ∩ solid| / |solid| and protrusion =
    |proxy \\ solid| / |proxy| over the same uniform points, and the one-way Hausdorff distance from the proxy's
    surface to the mesh (mean and max of |Φ_exact| there), in % of the box diagonal."""
    from dmf.apps.proxies import proxy_error

    out = proxy_error(phi_proxy, phi_exact, diagonal)
    a, b = np.asarray(phi_proxy) < 0, np.asarray(phi_exact) < 0
    out["coverage"] = float(np.sum(a & b) / max(1, np.sum(b)))
    out["protrusion"] = float(np.sum(a & ~b) / max(1, np.sum(a)))
    d = np.abs(np.asarray(exact_sdf(surface_points), np.float64))
    out["hausdorff_mean_percent"] = float(100 * np.mean(d) / diagonal)
    out["hausdorff_max_percent"] = float(100 * np.max(d) / diagonal)
    return out


# Ours: (label, candidates, the Φ the picked spheres are fitted to: None, "mesh" or "learned").
OURS = (("ours, learned M", "learned", None), ("ours, learned M + fit to the mesh", "learned", "mesh"),
        ("ours, learned M + fit to the learned Φ", "learned", "learned"), ("ours, exact M", "exact", None))
HEADLINE = "ours, learned M + fit to the mesh"


def compare(spec, geometry, learned, exact_candidates, evaluation, budgets, cache, seed: int, progress,
            learned_sdf) -> dict:
    """Every method at every budget: ours (`OURS`: furthest spheres on the learned or the exact M, K = budget/4,
    as picked or fitted, `dmf.apps.proxies.fit_proxies`) and each peer's best setting within the budget
    (`settings_for`), with the metrics of `proxy_metrics`, bytes (float32 numbers, int32 indices) and wall time.
    ``learned`` and ``exact_candidates`` are (points, centres, radii, seconds to get them); ``evaluation`` is
    (uniform points, exact Φ there, box diagonal); ``learned_sdf`` the network's Φ (numpy in, numpy out)."""
    from dmf.apps import proxies

    q, phi, diag = evaluation
    exact_sdf = geometry.signed_distance
    lo, hi = (np.asarray(v, np.float64) for v in geometry.bounds(0.0))
    x_fit = proxies.fit_points(lo, hi, learned[0], seed)
    targets = {"mesh": exact_sdf(x_fit), "learned": learned_sdf(x_fit)}
    candidates = {"learned": learned, "exact": exact_candidates}
    rows: dict[str, list] = {label: [] for label, _, _ in OURS}
    for budget in progress(budgets, f"{spec.name} budgets (ours)"):
        k = budget // 4
        picked = {}  # eq. 12's spheres of each candidate set, shared by its rows as picked and fitted
        for label, source, fit in OURS:
            pts, c, r, seconds = candidates[source]
            if source not in picked:
                t0 = time.perf_counter()
                chosen = proxies.select_proxies(pts, c, r, k, "furthest", seed, inside_sdf=exact_sdf)
                picked[source] = (chosen, time.perf_counter() - t0)
            s, pick_s = picked[source]
            t0 = time.perf_counter()
            if fit is not None:
                s = proxies.fit_proxies(s, x_fit, targets[fit])
            took = seconds + pick_s + time.perf_counter() - t0
            m = proxy_metrics(proxies.union_of_spheres_sdf(s.centers, s.radii, q), phi, diag,
                              spheres_surface_points(s.centers, s.radii, SURFACE_POINTS, seed), exact_sdf)
            rows[label].append({"budget": budget, "spheres": k, "floats": s.floats, "bytes": 4 * s.floats,
                                "seconds": took, **m})
    if not peers_available() or geometry.path is None:
        return {"rows": rows, "peers": None}
    raw = trimesh.load(geometry.path, force="mesh")
    norm = geometry.normalization
    tried: dict[str, list] = {p: [] for p in PEERS}
    for tool in PEERS:
        rows[tool] = []
        for budget in progress(budgets, f"{spec.name} budgets ({tool})"):
            best = None
            for hulls, vertices in settings_for(budget):
                h = decompose(tool, pathlib.Path(geometry.path), raw, hulls, vertices, cache, seed)
                parts = [(norm.to_normalized(v), f) for v, f in h.parts]
                m = proxy_metrics(hulls_sdf(parts, q), phi, diag, hulls_surface_points(parts, SURFACE_POINTS, seed),
                                  exact_sdf)
                row = {"budget": budget, "hulls_asked": hulls, "vertices_asked": vertices, "hulls": len(parts),
                       "floats": h.floats, "bytes": 4 * h.floats, "seconds": h.seconds, **m}
                tried[tool].append(row)
                if h.floats <= budget and (best is None or m["mae_percent"] < best["mae_percent"]):
                    best = row
            if best is not None:
                rows[tool].append(best)
    return {"rows": rows, "peers": tried}


def goal_check(rows: dict) -> list[dict]:
    """Per budget: ours (`HEADLINE`) against the better peer: the goal is at most half its %MAE and at least its IoU."""
    out = []
    for ours in rows.get(HEADLINE, []):
        peers = [r for tool in PEERS for r in rows.get(tool, []) if r["budget"] == ours["budget"]]
        if not peers:
            continue
        best_mae = min(r["mae_percent"] for r in peers)
        best_iou = max(r["iou"] for r in peers)
        out.append({"budget": ours["budget"], "ours_mae": ours["mae_percent"], "peer_mae": best_mae,
                    "mae_ratio": ours["mae_percent"] / best_mae, "ours_iou": ours["iou"], "peer_iou": best_iou,
                    "met": ours["mae_percent"] <= 0.5 * best_mae and ours["iou"] >= best_iou})
    return out
