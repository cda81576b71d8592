"""Exact geometry of a triangle mesh: the ground truth for supervision and for every metric.

libigl does the distance queries, winding numbers and ray casts (float64, outside jit). The backface
distance, which libigl has no tree for, is found in JAX: `ExactMesh.backface_distance` runs the fast exact
search of `dmf.geometry.backface_search` (Morton-ordered face blocks and query tiles with conservative bounds,
docs/algorithms.md §3), and `backface_min` is the brute force over all faces (a fused loop), kept as the
reference of the tests and as `backface_distance(method="brute")`. Both pick the winning face in float32 in a
unit frame; the winner is then re-measured in float64. Every query is chunked, so 1e7 points run in bounded
memory.
"""
from __future__ import annotations

import igl
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from dmf.chunking import map_chunked, power_of_two_chunk
from dmf.geometry.backface_search import FaceBlocks, backface_search, face_blocks
from dmf.geometry.backface_search import point_triangle_sqdist_soa  # noqa: F401  (its home before the search)
from dmf.geometry.mesh import Mesh

POINT_CHUNK = 1 << 17
REMEASURE_CHUNK = 1 << 14  # rows per pass of `point_triangle_sqdist`
BACKFACE_CHUNK = 1 << 15  # points per call of the brute force (`backface_distance(method="brute")`)
# Bisection tolerance of the medial field, as a fraction of the mesh size. On a faceted surface
# dist(p + r u) - r dips a little below 0 before the true radius (docs/findings.md F1: ~1e-4 at r*/2 on a
# 160-facet tube), so a tolerance far below the facet error stops the bisection early.
MEDIAL_TOLERANCE = 1e-3
# Exterior spokes whose maximal ball is larger than this many mesh sizes count as unbounded.
MEDIAL_SEARCH_LIMIT = 8.0
MEDIAL_BISECTIONS = 40
# Bisection stops once the bracket is this fraction of the size (far below the tolerance).
MEDIAL_PRECISION = 1e-6


def _chunks(n: int, size: int):
    for start in range(0, n, size):
        yield slice(start, min(start + size, n))


def _as_points(points, dim: int = 3) -> np.ndarray:
    p = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, dim))
    return p


class ExactMesh:
    """Exact queries against one mesh. Builds libigl's AABB tree once; holds no other state."""

    def __init__(self, mesh: Mesh):
        self.mesh = mesh
        self.V = mesh.vertices
        self.F = mesh.faces
        self.tree = igl.AABB()
        self.tree.init(self.V, self.F)
        tri = self.V[self.F]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        self.face_normals = n / np.linalg.norm(n, axis=1, keepdims=True)
        # Angle weighting halves the deviation from the smooth normal against area weighting (0.15° vs 0.34°
        # on a 5k-face icosphere), and the medial radius along a spoke is sensitive to that tilt.
        self.vertex_normals = np.ascontiguousarray(
            igl.per_vertex_normals(self.V, self.F, igl.PER_VERTEX_NORMALS_WEIGHTING_TYPE_ANGLE)
        )
        lo, hi = mesh.bounds
        self.size = float(np.max(hi - lo))
        # The float32 backface kernel runs in a unit frame so that its rounding is relative to the size.
        self.frame_center = 0.5 * (lo + hi)
        self.frame_scale = 1.0 / self.size
        self._face_table = None
        self._face_blocks = None

    # ------------------------------------------------------------------ distances
    def unsigned_distance(self, points) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(distance, closest point, closest face) for each point."""
        P = _as_points(points)
        dist = np.empty(len(P))
        closest = np.empty((len(P), 3))
        face = np.empty(len(P), dtype=np.int64)
        for s in _chunks(len(P), POINT_CHUNK):
            sq, idx, c = self.tree.squared_distance(self.V, self.F, P[s])
            dist[s], closest[s], face[s] = np.sqrt(np.maximum(sq, 0.0)), c, idx
        return dist, closest, face

    def inside(self, points) -> np.ndarray:
        """Inside test by the fast generalised winding number: right even on open or mis-wound meshes."""
        P = _as_points(points)
        w = np.empty(len(P))
        for s in _chunks(len(P), POINT_CHUNK):
            w[s] = igl.fast_winding_number(self.V, self.F, P[s])
        return w > 0.5

    def signed_distance(self, points) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(sdf, closest point, closest face); sdf < 0 inside, sign from the winding number."""
        dist, closest, face = self.unsigned_distance(points)
        sign = np.where(self.inside(points), -1.0, 1.0)
        return sign * dist, closest, face

    def spoke_direction(self, points, sdf=None, closest=None, face=None) -> np.ndarray:
        """u = (x - p)/|x - p| with p the closest surface point; on the surface, the face normal pointing to x's side."""
        P = _as_points(points)
        if sdf is None:
            sdf, closest, face = self.signed_distance(P)
        delta = P - closest
        norm = np.linalg.norm(delta, axis=1)
        on_surface = norm <= 1e-12 * self.size
        fallback = self.face_normals[face] * np.where(sdf <= 0, -1.0, 1.0)[:, None]
        u = np.where(on_surface[:, None], fallback, delta / np.where(on_surface, 1.0, norm)[:, None])
        return u

    # ------------------------------------------------------------------ rays and samples
    def ray_first_hit(self, origins, directions) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(t, hit, face) of the first intersection along each ray; t = inf and face = -1 on a miss."""
        O = _as_points(origins)
        D = _as_points(directions)
        D = np.ascontiguousarray(D / np.linalg.norm(D, axis=1, keepdims=True))
        t = np.full(len(O), np.inf)
        face = np.full(len(O), -1, dtype=np.int64)
        for s in _chunks(len(O), POINT_CHUNK):
            idx, tt, _ = self.tree.intersect_ray_first(self.V, self.F, O[s], D[s])
            hit = idx >= 0
            t[s] = np.where(hit, tt, np.inf)
            face[s] = idx
        return t, face >= 0, face

    def sample_surface(self, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """n area-uniform surface points with normals interpolated from the vertex normals (the release's choice)."""
        rng = np.random.default_rng(seed)
        tri = self.V[self.F]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        face = rng.choice(len(self.F), size=n, p=area / area.sum())
        r1, r2 = rng.random(n), rng.random(n)
        s = np.sqrt(r1)
        bary = np.stack([1.0 - s, s * (1.0 - r2), s * r2], axis=1)
        points = np.einsum("nk,nkd->nd", bary, tri[face])
        normals = np.einsum("nk,nkd->nd", bary, self.vertex_normals[self.F[face]])
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        return points, normals

    # ------------------------------------------------------------------ medial field
    def medial_field(
        self,
        points,
        cap: float = np.inf,
        tolerance: float = MEDIAL_TOLERANCE,
        search_limit: float = MEDIAL_SEARCH_LIMIT,
        bisections: int = MEDIAL_BISECTIONS,
        progress=None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ground-truth medial field M(x) with its medial centre, inside and outside (docs/algorithms.md §1).

        With p the closest point and u the spoke, M(x) = sup{r >= |Φ(x)| : dist(p + r u) >= r - τ}.
        The balls tangent at p are nested along the spoke, so emptiness is monotone in r: a doubling
        search brackets the radius, then bisection narrows it. Spokes still empty at `search_limit`
        sizes never meet the medial axis: M = inf there, or `cap` when finite (and the centre is inf).
        Returns (M, center, inside).
        """
        P = _as_points(points)
        M = np.empty(len(P))
        center = np.empty((len(P), 3))
        inside = np.empty(len(P), dtype=bool)
        chunk = POINT_CHUNK // 4
        for s in _chunks(len(P), chunk):
            M[s], center[s], inside[s] = self._medial_chunk(P[s], cap, tolerance * self.size, search_limit * self.size, bisections)
            if progress is not None:
                progress(s.stop - s.start)
        return M, center, inside

    def _empty_ball(self, p, u, r, tau) -> np.ndarray:
        c = np.ascontiguousarray(p + r[:, None] * u)
        sq, _, _ = self.tree.squared_distance(self.V, self.F, c)
        return np.sqrt(np.maximum(sq, 0.0)) >= r - tau

    def smooth_normal(self, closest, face) -> np.ndarray:
        """Outward normal at surface points, interpolated from the vertex normals (Phong)."""
        tri = self.V[self.F[face]]
        # Barycentric coordinates of the closest point in its face.
        v0, v1, v2 = tri[:, 0], tri[:, 1], tri[:, 2]
        e0, e1, ep = v1 - v0, v2 - v0, closest - v0
        d00, d01, d11 = (e0 * e0).sum(1), (e0 * e1).sum(1), (e1 * e1).sum(1)
        d20, d21 = (ep * e0).sum(1), (ep * e1).sum(1)
        den = d00 * d11 - d01 * d01
        bv = (d11 * d20 - d01 * d21) / den
        bw = (d00 * d21 - d01 * d20) / den
        bary = np.clip(np.stack([1.0 - bv - bw, bv, bw], axis=1), 0.0, 1.0)
        n = np.einsum("nk,nkd->nd", bary, self.vertex_normals[self.F[face]])
        return n / np.linalg.norm(n, axis=1, keepdims=True)

    def medial_spoke(self, points, sdf, closest, face, max_angle_deg: float = 15.0) -> np.ndarray:
        """The spoke direction used for the medial field.

        (x - p)/|x - p| is the faceted mesh's own spoke; it is tilted from the smooth surface's normal by up
        to a facet angle, so it misses the medial axis of the shape the mesh approximates (on a faceted
        sphere it misses the centre by up to an edge length, and the maximal ball along it shrinks by
        O(R)). The interpolated vertex normal at p follows the smooth surface; at sharp features (where
        the two disagree by more than `max_angle_deg`) the faceted spoke is kept.
        Outside, the faceted spoke is kept everywhere: a spoke tilted off the facet normal pokes its
        growing ball through a convex surface by ~r·α²/2, which would make unbounded spokes finite; and
        exterior errors measured on a posed torus are the same either way (BUILD_NOTES.md).
        """
        exact = self.spoke_direction(points, sdf, closest, face)
        smooth = -self.smooth_normal(closest, face)
        agree = np.einsum("nd,nd->n", exact, smooth) >= np.cos(np.deg2rad(max_angle_deg))
        return np.where((agree & (sdf < 0))[:, None], smooth, exact)

    def _medial_chunk(self, P, cap, tau, limit, bisections):
        sdf, closest, face = self.signed_distance(P)
        u = self.medial_spoke(P, sdf, closest, face)
        phi = np.abs(sdf)
        lo = phi.copy()  # the ball of radius |Φ| around x is empty by definition
        step = np.full(len(P), 1e-2 * self.size)
        hi = np.full(len(P), np.inf)
        open_ = np.ones(len(P), dtype=bool)
        while np.any(open_):
            idx = np.nonzero(open_)[0]
            r = np.minimum(lo[idx] + step[idx], limit)
            empty = self._empty_ball(closest[idx], u[idx], r, tau)
            lo[idx[empty]] = r[empty]
            hi[idx[~empty]] = r[~empty]
            step[idx] *= 2.0
            open_[idx] = empty & (r < limit)
        bounded = np.isfinite(hi)
        idx = np.nonzero(bounded)[0]
        a, b = lo[idx], hi[idx]
        # Halve until the bracket is far below the tolerance; each point stops on its own.
        for _ in range(bisections):
            todo = np.nonzero(b - a > MEDIAL_PRECISION * self.size)[0]
            if len(todo) == 0:
                break
            mid = 0.5 * (a[todo] + b[todo])
            empty = self._empty_ball(closest[idx[todo]], u[idx[todo]], mid, tau)
            a[todo] = np.where(empty, mid, a[todo])
            b[todo] = np.where(empty, b[todo], mid)
        M = np.full(len(P), np.inf)
        M[idx] = 0.5 * (a + b)
        center = np.full((len(P), 3), np.inf)
        center[idx] = closest[idx] + M[idx, None] * u[idx]
        # The smooth spoke may leave x's own ball a hair outside the tolerance: M >= |Φ| holds by definition.
        M = np.where(bounded, np.maximum(M, phi), cap)
        return M, center, sdf < 0

    # ------------------------------------------------------------------ backface distance
    def backface_distance(self, points, sdf=None, method: str = "search", progress: bool = False) -> np.ndarray:
        """Exact backface distance b (docs/algorithms.md §3): sign(Φ)·min over faces whose plane has p on its
        inner side (or on it) of dist(p, T). Inside, b = Φ. The face is found in float32 by the search
        (`dmf.geometry.backface_search`, method="search") or by the brute force over all faces (`backface_min`,
        method="brute", about P·F/5e7 s on 2 cores), then re-measured in float64."""
        if method not in ("search", "brute"):
            raise ValueError(f"method must be 'search' or 'brute', got {method!r}")
        P = _as_points(points)
        if sdf is None:
            sdf, _, _ = self.signed_distance(P)
        b = np.array(sdf, dtype=np.float64)
        outside = np.nonzero(sdf > 0)[0]
        if len(outside) == 0:
            return b
        table = self.backface_table()
        no_slack = np.zeros(table.shape[0], np.float32)
        Q = self.to_unit_frame(P[outside])
        if method == "search":
            best_face = backface_search(self.backface_blocks(), Q, no_slack, progress=progress)[1]
        else:
            best_face = map_chunked(lambda q: backface_min(q, table, jnp.asarray(no_slack))[1], Q,
                                    power_of_two_chunk(len(Q), BACKFACE_CHUNK), pad="zero").astype(np.int64)
        found = best_face >= 0
        d = np.full(len(outside), np.inf)
        if np.any(found):
            d[found] = np.sqrt(point_triangle_sqdist(P[outside[found]], self.V[self.F[best_face[found]]]))
        b[outside] = d
        return b

    def to_unit_frame(self, points) -> np.ndarray:
        """Points (N, 3) in the float32 unit frame of the backface kernels, (x − frame_center)·frame_scale."""
        return ((np.asarray(points, np.float64) - self.frame_center) * self.frame_scale).astype(np.float32)

    def backface_blocks(self) -> FaceBlocks:
        """The face table in Morton-ordered blocks for `dmf.geometry.backface_search`. Built once."""
        if self._face_blocks is None:
            self._face_blocks = face_blocks(self.backface_table())
        return self._face_blocks

    def backface_table(self) -> jax.Array:
        """The faces for `backface_min`, in the unit frame (x − frame_center)·frame_scale: (F, 12) float32
        rows (a, b − a, c − a, n) with n = (b − a) × (c − a) unnormalised. Built once."""
        if self._face_table is None:
            V = (self.V - self.frame_center) * self.frame_scale
            tri = V[self.F]
            a, ab, ac = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
            n = np.cross(ab, ac)
            self._face_table = jnp.asarray(np.concatenate([a, ab, ac, n], axis=1).astype(np.float32))
        return self._face_table


@jax.jit
def backface_min(points, faces, slack):
    """The brute force: over the faces that count for each point, the min squared distance and its face (-1 if
    none), visiting every face for every point. The reference of the tests; the fast path with the same answer is
    `dmf.geometry.backface_search.backface_search`.

    points (P, 3) and faces (F, 12) (`ExactMesh.backface_table`) in the unit frame, float32. Face i counts when
    n_i·(p − a_i) ≤ slack[i]: slack = 0 is the backface test of a point (the exact BDF), a positive slack
    the relaxed test for a whole cell around p (`dmf.fields.grids.relaxed_cell_bdf`).

    A fori_loop over faces with the points as vector lanes keeps everything in registers/L2; the
    broadcast (points x all faces) form materialises temporaries and runs ~200x slower on a CPU."""
    px, py, pz = points[:, 0], points[:, 1], points[:, 2]

    def body(i, carry):
        best, arg = carry
        d, side = point_triangle_sqdist_soa(px, py, pz, faces[i])
        d = jnp.where(side <= slack[i], d, jnp.inf)
        better = d < best
        return jnp.where(better, d, best), jnp.where(better, i, arg)

    init = (jnp.full(points.shape[0], jnp.inf, jnp.float32), jnp.full(points.shape[0], -1, jnp.int32))
    return lax.fori_loop(0, faces.shape[0], body, init)


def point_triangle_sqdist(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """float64 squared distance between paired points (N,3) and triangles (N,3,3): the projection onto the plane
    where it falls inside the triangle, else the nearest of the three edges.

    Component arrays rather than (N, 3) products, in chunks that keep the temporaries in cache: this
    re-measures every winner of the backface searches (16M per 128³ correction), several times faster than
    the einsum form over all rows at once."""
    p = np.asarray(points, np.float64)
    T = np.asarray(triangles, np.float64)
    if len(p) > REMEASURE_CHUNK:
        return np.concatenate([point_triangle_sqdist(p[s], T[s]) for s in _chunks(len(p), REMEASURE_CHUNK)])
    ax, ay, az = T[:, 0, 0], T[:, 0, 1], T[:, 0, 2]
    abx, aby, abz = T[:, 1, 0] - ax, T[:, 1, 1] - ay, T[:, 1, 2] - az
    acx, acy, acz = T[:, 2, 0] - ax, T[:, 2, 1] - ay, T[:, 2, 2] - az
    apx, apy, apz = p[:, 0] - ax, p[:, 1] - ay, p[:, 2] - az
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    abab = abx * abx + aby * aby + abz * abz
    acac = acx * acx + acy * acy + acz * acz
    abac = abx * acx + aby * acy + abz * acz
    den = abab * acac - abac * abac
    vn = acac * d1 - abac * d2  # barycentric coordinates of the projection, times den
    wn = abab * d2 - abac * d1
    interior = (vn >= 0) & (wn >= 0) & (vn + wn <= den) & (den > 0)
    safe = np.where(interior, den, 1.0)
    v, w = np.where(interior, vn / safe, 0.0), np.where(interior, wn / safe, 0.0)
    qx, qy, qz = apx - v * abx - w * acx, apy - v * aby - w * acy, apz - v * abz - w * acz

    def segment(ox, oy, oz, ex, ey, ez, ee):
        t = np.clip((ox * ex + oy * ey + oz * ez) / np.maximum(ee, 1e-300), 0.0, 1.0)
        rx, ry, rz = ox - t * ex, oy - t * ey, oz - t * ez
        return rx * rx + ry * ry + rz * rz

    bcx, bcy, bcz = acx - abx, acy - aby, acz - abz
    edges = np.minimum(segment(apx, apy, apz, abx, aby, abz, abab), segment(apx, apy, apz, acx, acy, acz, acac))
    edges = np.minimum(edges, segment(apx - abx, apy - aby, apz - abz, bcx, bcy, bcz, bcx * bcx + bcy * bcy + bcz * bcz))
    return np.where(interior, np.minimum(qx * qx + qy * qy + qz * qz, edges), edges)


def backface_distance_bruteforce(mesh: Mesh, points) -> np.ndarray:
    """The definition, face by face, with libigl's point-mesh distance on each point's backfacing faces.

    For tests only: one libigl query per point. The sign is the winding-number sign, as in ExactMesh."""
    P = _as_points(points)
    V, F = mesh.vertices, mesh.faces
    tri = V[F]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    inside = igl.fast_winding_number(V, F, P) > 0.5
    out = np.empty(len(P))
    for i, p in enumerate(P):
        counted = np.einsum("fd,fd->f", n, p - tri[:, 0]) <= 0
        if inside[i]:
            sq, _, _ = igl.point_mesh_squared_distance(p[None], V, F)
            out[i] = -np.sqrt(sq[0])
        elif not np.any(counted):
            out[i] = np.inf
        else:
            sub = np.ascontiguousarray(F[counted])
            sq, _, _ = igl.point_mesh_squared_distance(p[None], V, sub)
            out[i] = np.sqrt(sq[0])
    return out
