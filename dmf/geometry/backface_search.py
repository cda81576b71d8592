"""Fast exact backface search: the face that gives each point its backface distance, without visiting every face.

For a query point p and per-face slacks s_i, face i *counts* when n_i·(p − a_i) ≤ s_i (s = 0: the backface
test of `dmf.geometry.exact.backface_min`; s > 0: the relaxed test for a whole cell, `dmf.fields.grids`). The
answer is the counting face nearest to p. `dmf.geometry.exact.backface_min` finds it by brute force; this module
finds the same face (up to float32 near-ties, which the float64 re-measure of the winner makes irrelevant) with
conservative bounds, in three steps, all on float32 data in the unit frame of `ExactMesh.backface_table`:

1. Faces are sorted by the Morton code of their centroid and cut into blocks of `BLOCK` faces, each with its
   AABB and a cone that bounds its normals (`face_blocks`, once per mesh). Query points are sorted by Morton
   code and cut into tiles of at most `TILE` points (`morton_tiles`, or the caller's `grouped_tiles`), each
   with its AABB (centre c, half extents h, radius r = ‖h‖).
2. Per tile, the candidates. A block is *open* for a tile unless its normal cone proves every face of it
   front-facing from the whole tile box; open blocks are ranked by their box-to-box distance L to the tile.
   For each face of an opened block, from the tile centre alone: it *may count* (n·(c − a) − |n|·h ≤ s), it
   *surely counts* (n·(c − a) + |n|·h ≤ s), and dist(p, T) ≥ max(dist(c, T) − r, L) for every p of the tile.
   A surely-counting face bounds every point's answer: b(p) ≤ dist(p, T) ≤ dist(c, T) + r, and U is the least
   such bound. So only faces that may count and whose lower bound is ≤ U can win for some point: the
   candidates. U comes from the `KB_START` nearest blocks (`_tile_bound`); then every open block with L ≤ U is
   opened (`_tile_candidates`, which can only tighten U), so no face is left out.
3. Per tile (`_tile_nearest`): the exact float32 test and distance of `backface_min`, for every point of the tile
   against its candidates only (points as vector lanes, candidates in chunks), keeping the nearest.

Every bound carries a margin of 1e-5 of the unit size (distances) or of ‖n‖·(1 + ‖p‖ + ‖a‖) (plane sides),
about 100x the float32 rounding of the quantities involved, so pruning can only keep more faces than needed,
never drop the brute-force winner. On XLA:CPU the layout decides the speed: every array is components first
((3, nb), (12, nb, B)) so that the long axes are the vector lanes (a minor axis of 3 or 12 ran 2-15x slower).
Measured with `benchmarks/bdf_speed.py`: a few tens of candidates per point for compact tiles (grid sub-cells),
a few hundred to a thousand for scattered points, whose tiles are larger.
"""
from __future__ import annotations

import functools
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from tqdm import tqdm

BLOCK = 32  # faces per block
TILE = 64  # query points per tile
KB_START = 16  # blocks opened per tile for its first bound
FACE_CHUNK = 64  # candidates per step of `_tile_nearest`
# Margins in the unit frame (mesh size 1). float32 rounding of every quantity below is ~1e-7 of it; the
# margins are 100x that, so the bounds stay conservative with room to spare.
DIST_MARGIN = 1e-5
SIDE_MARGIN = 1e-5
KERNEL_TILES = 128  # tiles per call of `_tile_nearest`: temporaries of KERNEL_TILES x FACE_CHUNK x TILE floats
KERNEL_WIDTH_STEP = 8  # candidate widths of `_tile_nearest` calls: FACE_CHUNK times a power of this,
KERNEL_WIDE = 4096  # up to this width (then powers of two)
BLOCK_PAIRS = 1 << 19  # (tiles x opened faces) per call of `_tile_bound` and `_tile_candidates`


class FaceBlocks(NamedTuple):
    """The faces of one mesh in Morton-ordered blocks (`face_blocks`).

    cols (12, nb·B + 1) float32: the face table rows, block by block, stored components first (XLA:CPU runs the
    distance over a components-first gather about 2x faster than over slices of rows); the short last block
    repeats its last face (a padding row, never counted: its slack is −inf), and a final sentinel row pads
    candidate lists.
    face_id (nb·B + 1,) int64: the face index of each row, −1 for padding and the sentinel.
    lo, hi (3, nb) float32: block AABBs, rounded outwards. cone (9, nb) float32: centre o, normal axis u,
    cos θ of the widest normal from u, ρ = max ‖a_i − o‖ over the block's plane points a_i, and max ‖a_i‖.
    Everything is stored components first, the layout XLA:CPU vectorises."""

    cols: jax.Array
    face_id: np.ndarray
    lo: jax.Array
    hi: jax.Array
    cone: jax.Array
    block: int


def _spread_bits(x: np.ndarray) -> np.ndarray:
    """The bits of x (uint64, < 2^21) moved to every third position."""
    x = x & np.uint64(0x1FFFFF)
    x = (x | x << np.uint64(32)) & np.uint64(0x1F00000000FFFF)
    x = (x | x << np.uint64(16)) & np.uint64(0x1F0000FF0000FF)
    x = (x | x << np.uint64(8)) & np.uint64(0x100F00F00F00F00F)
    x = (x | x << np.uint64(4)) & np.uint64(0x10C30C30C30C30C3)
    x = (x | x << np.uint64(2)) & np.uint64(0x1249249249249249)
    return x


def morton_codes(cells: np.ndarray) -> np.ndarray:
    """Morton codes (uint64) of integer lattice cells (N, 3), each coordinate < 2^21."""
    q = np.asarray(cells).astype(np.uint64)
    return _spread_bits(q[:, 0]) | (_spread_bits(q[:, 1]) << np.uint64(1)) | (_spread_bits(q[:, 2]) << np.uint64(2))


def _lattice_codes(points: np.ndarray, bits: int = 16) -> np.ndarray:
    p = np.asarray(points, np.float64)
    lo, hi = p.min(0), p.max(0)
    scale = (2 ** bits - 1) / np.maximum(hi - lo, 1e-30)
    return morton_codes(((p - lo) * scale).astype(np.uint64))


def morton_order(points: np.ndarray, bits: int = 16) -> np.ndarray:
    """The permutation that sorts points (N, 3) by the Morton code of their cell in a 2^bits lattice over their
    bounding box: consecutive runs are spatially compact (a full lattice gives aligned 2^k cubes)."""
    if len(points) == 0:
        return np.zeros(0, np.int64)
    return np.argsort(_lattice_codes(points, bits), kind="stable")


def _bit_length(x: np.ndarray) -> np.ndarray:
    return np.frexp(x.astype(np.float64))[1]  # exact below 2^53; 0 for 0


def _split(seg_starts: np.ndarray, n: int, tile: int) -> np.ndarray:
    """Starts of tiles of at most `tile` points that cut each segment [seg_starts[i], seg_starts[i+1]) of n."""
    length = np.diff(np.append(seg_starts, n))
    pieces = -(-length // tile)
    first = np.repeat(np.cumsum(pieces) - pieces, pieces)
    return np.repeat(seg_starts, pieces) + (np.arange(pieces.sum()) - first) * tile


def morton_tiles(points: np.ndarray, tile: int = TILE) -> tuple[np.ndarray, np.ndarray]:
    """(order, starts): the Morton order of points (N, 3) and the starts of its tiles of at most `tile` points.

    A run of the Morton curve can jump across the box (from one octant to the next); a tile that spans such a
    jump is two far-apart clusters in one box, and its bounds are loose for both. So runs are also cut wherever
    consecutive codes first differ at an octree level well above the one a typical tile spans."""
    code = _lattice_codes(points)
    order = np.argsort(code, kind="stable")
    sc = code[order]
    n = len(sc)
    if n <= tile:
        return order, np.zeros(1, np.int64)
    jump = _bit_length(sc[1:] ^ sc[:-1])
    heads = np.arange(0, n - tile + 1, tile)
    typical = int(np.median(_bit_length(sc[heads + tile - 1] ^ sc[heads])))
    cuts = np.nonzero(jump >= typical + 3)[0] + 1  # one octree level above the typical span
    return order, _split(np.concatenate([[0], cuts]).astype(np.int64), n, tile)


def grouped_tiles(group: np.ndarray, tile: int = TILE) -> np.ndarray:
    """Starts of tiles of at most `tile` points for points already ordered by a group label (N,), e.g. the 2x2x2
    cells whose sub-cells they are: a tile never spans two groups."""
    group = np.asarray(group)
    heads = np.concatenate([[0], np.nonzero(group[1:] != group[:-1])[0] + 1]).astype(np.int64)
    return _split(heads, len(group), tile)


def face_blocks(table, block: int = BLOCK) -> FaceBlocks:
    """Blocks of `block` faces of a face table (F, 12) (`ExactMesh.backface_table`), sorted by the Morton code of
    the face centroids, with their AABBs and normal cones (float64 here, stored float32 rounded outwards)."""
    t32 = np.asarray(table, np.float32)
    t = t32.astype(np.float64)
    F = len(t)
    a, ab, ac, n = t[:, 0:3], t[:, 3:6], t[:, 6:9], t[:, 9:12]
    tri = np.stack([a, a + ab, a + ac], axis=1)
    order = morton_order(tri.mean(axis=1))
    nb = -(-F // block)
    pad = nb * block - F
    # The padding of the short last block repeats its last face, so the block's box and cone stay its own.
    idx = np.concatenate([order, np.full(pad, order[-1])]).reshape(nb, block)
    real = np.concatenate([np.ones(F, bool), np.zeros(pad, bool)]).reshape(nb, block)
    btri = tri[idx]  # (nb, B, 3, 3)
    lo = np.nextafter(btri.min(axis=(1, 2)).astype(np.float32), np.float32(-np.inf))
    hi = np.nextafter(btri.max(axis=(1, 2)).astype(np.float32), np.float32(np.inf))
    nn = np.linalg.norm(n, axis=1)
    unit = np.where(nn[:, None] > 0, n / np.where(nn > 0, nn, 1.0)[:, None], 0.0)[idx]  # (nb, B, 3)
    axis = unit.sum(axis=1)
    length = np.linalg.norm(axis, axis=1, keepdims=True)
    axis = np.where(length > 1e-9, axis / np.where(length > 1e-9, length, 1.0), np.array([0.0, 0.0, 1.0]))
    has_normal = (nn[idx] > 0)
    cos_theta = np.where(has_normal, np.einsum("bkd,bd->bk", unit, axis), 1.0).min(axis=1)
    # A little wider than measured, for the float32 storage of the axis and of the normals themselves.
    cos_theta = np.clip(cos_theta - 1e-6, -1.0, 1.0)
    centre = 0.5 * (btri.min(axis=(1, 2)) + btri.max(axis=(1, 2)))
    rho = np.linalg.norm(a[idx] - centre[:, None, :], axis=2).max(axis=1) * (1 + 1e-6) + 1e-7
    far = np.linalg.norm(a[idx], axis=2).max(axis=1) * (1 + 1e-6)
    cone = np.concatenate([centre, axis, cos_theta[:, None], rho[:, None], far[:, None]], axis=1)
    rows = np.concatenate([t32[idx.reshape(-1)], t32[order[:1]]])
    face_id = np.concatenate([np.where(real.reshape(-1), idx.reshape(-1), -1), [-1]]).astype(np.int64)
    return FaceBlocks(cols=jnp.asarray(np.ascontiguousarray(rows.T)), face_id=face_id,
                      lo=jnp.asarray(np.ascontiguousarray(lo.T)), hi=jnp.asarray(np.ascontiguousarray(hi.T)),
                      cone=jnp.asarray(np.ascontiguousarray(cone.T.astype(np.float32))), block=block)


def _block_slack(blocks: FaceBlocks, slack) -> tuple[jax.Array, jax.Array]:
    """Slack per row (−inf on padding and the sentinel) and, per block, the largest slack relative to ‖n‖ (with the
    side margin), for the cone test. A face with n = 0 counts wherever its slack is ≥ 0: its block is always open."""
    s = np.asarray(slack, np.float32)
    normals = np.asarray(blocks.cols[9:12], np.float64)
    fid = blocks.face_id
    s_row = np.where(fid >= 0, s[np.maximum(fid, 0)], -np.inf).astype(np.float32)
    nn = np.linalg.norm(normals, axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.where(nn > 0, s_row.astype(np.float64) / np.where(nn > 0, nn, 1.0),
                       np.where(s_row >= 0, np.inf, -np.inf))
    nb = blocks.lo.shape[1]
    sigma = rel[: nb * blocks.block].reshape(nb, blocks.block).max(axis=1) + SIDE_MARGIN
    return jnp.asarray(s_row), jnp.asarray(sigma.astype(np.float32))


def point_triangle_sqdist_soa(px, py, pz, face):
    """Squared distance from points (px, py, pz) to one triangle given as (a, ab, ac, n), plus the plane side
    n·(p − a). The one float32 kernel of the brute force (`dmf.geometry.exact.backface_min`) and of the search;
    any broadcastable shapes."""
    ax, ay, az, abx, aby, abz, acx, acy, acz, nx, ny, nz = (face[i] for i in range(12))
    apx, apy, apz = px - ax, py - ay, pz - az
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    abab = abx * abx + aby * aby + abz * abz
    acac = acx * acx + acy * acy + acz * acz
    abac = abx * acx + aby * acy + abz * acz
    den = abab * acac - abac * abac
    v = (acac * d1 - abac * d2) / den
    w = (abab * d2 - abac * d1) / den
    side = nx * apx + ny * apy + nz * apz
    plane = side * side / (nx * nx + ny * ny + nz * nz)

    def segment(qx, qy, qz, ex, ey, ez, ee):
        s = jnp.clip((qx * ex + qy * ey + qz * ez) / ee, 0.0, 1.0)
        rx, ry, rz = qx - s * ex, qy - s * ey, qz - s * ez
        return rx * rx + ry * ry + rz * rz

    bcx, bcy, bcz = acx - abx, acy - aby, acz - abz
    e1 = segment(apx, apy, apz, abx, aby, abz, abab)
    e2 = segment(apx, apy, apz, acx, acy, acz, acac)
    e3 = segment(apx - abx, apy - aby, apz - abz, bcx, bcy, bcz, bcx * bcx + bcy * bcy + bcz * bcz)
    inside = (v >= 0) & (w >= 0) & (v + w <= 1)
    return jnp.where(inside, plane, jnp.minimum(jnp.minimum(e1, e2), e3)), side


def _open_blocks(tlo, thi, blo, bhi, cone, sigma):
    """Tile centres c, half extents h, radii r and the box-to-box distance L (T, nb) to every block that may hold a
    counting face for some point of the tile box (+inf for the others). Block data come components first
    (blo, bhi (3, nb), cone (8, nb)): XLA:CPU vectorises (T, nb) planes, not a minor axis of 3."""
    c = 0.5 * (tlo + thi)
    h = 0.5 * (thi - tlo)
    r = jnp.sqrt(jnp.sum(h * h, axis=1)) * (1 + 1e-6)  # (T,)
    cs = [c[:, i][:, None] for i in range(3)]
    # Box-to-box distance: a lower bound of dist(p, T) for every p in the tile and T in the block.
    L2 = 0.0
    for i in range(3):
        gap = jnp.maximum(0.0, jnp.maximum(blo[i][None] - thi[:, i][:, None], tlo[:, i][:, None] - bhi[i][None]))
        L2 = L2 + gap * gap
    L = jnp.sqrt(L2)  # (T, nb)
    # Normal cone: for p in the tile and face i in the block, n̂_i·(p − a_i) ≥ n̂_i·(c − o) − r − ρ and
    # n̂_i·v ≥ ‖v‖ cos(min(π, α + θ)) with α the angle from the cone axis u to v = c − o. A block whose lowest
    # such side is above every slack of its faces is front-facing from the whole tile: it cannot count.
    v = [cs[i] - cone[i][None] for i in range(3)]
    vn = jnp.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    ca = (v[0] * cone[3][None] + v[1] * cone[4][None] + v[2] * cone[5][None]) / jnp.maximum(vn, 1e-30)
    sa = jnp.sqrt(jnp.maximum(0.0, 1.0 - ca * ca))
    cos_t = cone[6][None]
    sin_t = jnp.sqrt(jnp.maximum(0.0, 1.0 - cos_t * cos_t))
    cos_sum = jnp.where(ca <= -cos_t, -1.0, ca * cos_t - sa * sin_t)
    lowest_side = vn * cos_sum - r[:, None] - cone[7][None]
    open_ = lowest_side <= sigma[None] + SIDE_MARGIN * (1.0 + vn + r[:, None])
    return c, h, r, jnp.where(open_, L, jnp.inf)


def _judge_faces(c, h, r, blk, Lb, soa, slack_b, far):
    """For the faces of the opened blocks blk (T, kb), judged from the tile centre: whether each may count for some
    point of the tile (T, kb, B), its lower bound on the distance from any point of the tile, and the tile's upper
    bound U (T,) from the faces that surely count for every point of it. soa (12, nb, B) and slack_b (nb, B) are
    the rows block by block, components first, so that one gather brings a whole block."""
    f = soa[:, blk]  # (12, T, kb, B)
    s = slack_b[blk]  # (T, kb, B)
    comps = tuple(f[i] for i in range(12))
    cx, cy, cz = (c[:, i][:, None, None] for i in range(3))
    d2, side = point_triangle_sqdist_soa(cx, cy, cz, comps)
    anx, any_, anz = jnp.abs(comps[9]), jnp.abs(comps[10]), jnp.abs(comps[11])
    hx, hy, hz = (h[:, i][:, None, None] for i in range(3))
    spread = anx * hx + any_ * hy + anz * hz  # max of |n·(p − c)| over the tile box
    # Covers the float32 rounding of n·(p − a) in the exact kernel and of these bounds themselves: that rounding
    # is a few ulps of ‖n‖·‖p − a‖, and ‖p − a‖ ≤ ‖c‖ + r + max ‖a‖ over the block (‖·‖₁ ≥ ‖·‖₂).
    reach = 1.0 + (jnp.sqrt(jnp.sum(c * c, axis=1)) + r)[:, None] + far[blk]  # (T, kb)
    margin = SIDE_MARGIN * (anx + any_ + anz) * reach[:, :, None]
    may = side - spread - margin <= s
    dc = jnp.sqrt(d2)
    sure = (side + spread + margin <= s) & jnp.isfinite(dc)
    # Any surely-counting face T bounds every point's answer: b(p) ≤ dist(p, T) ≤ dist(c, T) + r.
    U = jnp.min(jnp.where(sure, dc + r[:, None, None] + DIST_MARGIN, jnp.inf), axis=(1, 2))
    lower = jnp.maximum(dc - r[:, None, None], Lb[:, :, None]) - DIST_MARGIN
    # A face whose distance is NaN (degenerate) is kept wherever it may count: the exact kernel decides.
    lower = jnp.where(jnp.isfinite(dc), lower, -jnp.inf)
    return may, lower, U


@functools.partial(jax.jit, static_argnames=("k",))
def _nearest_blocks(tlo, thi, blo, bhi, cone, sigma, k):
    """The k nearest open blocks of each tile (T, k) and their box distances (T, k), ascending (inf: closed)."""
    _, _, _, L = _open_blocks(tlo, thi, blo, bhi, cone, sigma)
    neg, blk = lax.top_k(-L, k)
    return blk, -neg


@jax.jit
def _blocks_within(tlo, thi, U, blo, bhi, cone, sigma):
    """How many open blocks come within each tile's bound U (T,): the blocks `_tile_candidates` must open."""
    _, _, _, L = _open_blocks(tlo, thi, blo, bhi, cone, sigma)
    return jnp.sum((L - DIST_MARGIN <= U[:, None]).astype(jnp.int32), axis=1)


# The face judgement is its own call: fed by a top_k in the same program, XLA:CPU ran it about 3x slower.
@jax.jit
def _tile_bound(tlo, thi, blk, Lb, soa, slack_b, far):
    """The upper bound U (T,) of each tile from the faces of the opened blocks blk (T, kb), and each face's lower
    bound where it may count (T, kb, B) (inf where it cannot): a tile with no other block within U has its
    candidates here (lower ≤ U), without a second pass."""
    c, h = 0.5 * (tlo + thi), 0.5 * (thi - tlo)
    r = jnp.sqrt(jnp.sum(h * h, axis=1)) * (1 + 1e-6)
    may, lower, U = _judge_faces(c, h, r, blk, Lb, soa, slack_b, far)
    return U, jnp.where(may & jnp.isfinite(Lb)[:, :, None], lower, jnp.inf)


_tile_candidates = _tile_bound  # the same pass over more blocks; the name says what the search uses it for


@jax.jit
def _tile_nearest(points, cand, steps, cols, slack_rows):
    """points (T, Q, 3) and candidate rows (T, K) (K a multiple of FACE_CHUNK, padded with the sentinel row): over
    the first `steps` chunks of candidates, the nearest counting one per point, as (squared distance (T, Q), row
    (T, Q), −1 if none).

    Points are the vector lanes (Q minor) and candidates a short axis reduced per chunk, so every temporary
    is (T, FACE_CHUNK, Q) and stays in cache; `steps` is traced, so one compilation serves every count. The
    arg-min is a second pass for the equal value: XLA:CPU's variadic (value, index) reduction runs about 4x
    slower than the two plain ones."""
    T, Q, _ = points.shape
    px, py, pz = (points[:, :, i][:, None, :] for i in range(3))  # (T, 1, Q)
    kc = FACE_CHUNK
    lane = lax.broadcasted_iota(jnp.int32, (T, kc, Q), 1)

    def body(step, carry):
        best, arg = carry
        r = lax.dynamic_slice_in_dim(cand, step * kc, kc, axis=1)  # (T, kc)
        f = cols[:, r]  # (12, T, kc)
        s = slack_rows[r][:, :, None]
        d, side = point_triangle_sqdist_soa(px, py, pz, tuple(f[i][:, :, None] for i in range(12)))
        # A NaN distance (a degenerate face) never wins, as in the brute force's `d < best`.
        d = jnp.where((side <= s) & (d < jnp.inf), d, jnp.inf)  # (T, kc, Q)
        m = jnp.min(d, axis=1)
        j = jnp.min(jnp.where(d == m[:, None, :], lane, kc - 1), axis=1)
        row = jnp.take_along_axis(r, j, axis=1)
        better = m < best
        return jnp.where(better, m, best), jnp.where(better, row, arg)

    init = (jnp.full((T, Q), jnp.inf, jnp.float32), jnp.full((T, Q), -1, jnp.int32))
    return lax.fori_loop(0, steps, body, init)


def _pow2(n: int, floor: int) -> int:
    return max(floor, 1 << int(np.ceil(np.log2(max(n, 1)))))


def _padded(x: np.ndarray, n: int) -> np.ndarray:
    """x with its first axis padded to n by repeating its last row."""
    if len(x) == n:
        return x
    return np.concatenate([x, np.repeat(x[-1:], n - len(x), axis=0)])


class _Nearest:
    """Tiles queued by their number of candidate chunks and run through `_tile_nearest` `KERNEL_TILES` at a time,
    so that a call never loops longer than its tiles need; candidate arrays are padded to a power of two, so few
    shapes compile. Writes into best, arg (nt, Q)."""

    def __init__(self, tiles, cols, slack_rows, sentinel, best, arg):
        self.tiles, self.cols, self.slack_rows, self.sentinel = tiles, cols, slack_rows, sentinel
        self.best, self.arg = best, arg
        self.queue: dict[int, list] = {}

    def add(self, ids: np.ndarray, count: np.ndarray, cand: np.ndarray):
        """Tiles ids (n,) with count (n,) candidates, the first of each row of cand (n, ≥ max count)."""
        steps = np.maximum(1, -(-count // FACE_CHUNK))
        for s in np.unique(steps):
            sel = steps == s
            width = int(s) * FACE_CHUNK
            part = cand[sel, :width]
            if part.shape[1] < width:
                part = np.pad(part, ((0, 0), (0, width - part.shape[1])), constant_values=self.sentinel)
            q = self.queue.setdefault(int(s), [])
            q.append((ids[sel], part))
            if sum(len(i) for i, _ in q) >= KERNEL_TILES:
                all_ids = np.concatenate([i for i, _ in q])
                all_cand = np.concatenate([c for _, c in q])
                full = len(all_ids) // KERNEL_TILES * KERNEL_TILES
                for start in range(0, full, KERNEL_TILES):
                    self._run(all_ids[start:start + KERNEL_TILES], all_cand[start:start + KERNEL_TILES])
                self.queue[int(s)] = [(all_ids[full:], all_cand[full:])] if full < len(all_ids) else []

    def _run(self, ids: np.ndarray, cand: np.ndarray):
        steps = cand.shape[1] // FACE_CHUNK
        # The loop runs `steps` chunks whatever K, so a wider K costs only its copy: up to KERNEL_WIDE, widths in
        # steps of 8x compile fewer shapes (each compilation ~1 s, on the first call of a process); beyond, powers
        # of two keep the copy within 2x.
        K = FACE_CHUNK
        while K < cand.shape[1]:
            K *= KERNEL_WIDTH_STEP
        if K > KERNEL_WIDE:
            K = _pow2(cand.shape[1], FACE_CHUNK)
        padded = np.full((KERNEL_TILES, K), self.sentinel, np.int32)
        padded[:len(ids), :cand.shape[1]] = cand
        pts = _padded(self.tiles[ids], KERNEL_TILES)
        best, arg = jax.device_get(_tile_nearest(jnp.asarray(pts), jnp.asarray(padded), jnp.int32(steps), self.cols,
                                                 self.slack_rows))
        self.best[ids], self.arg[ids] = best[:len(ids)], arg[:len(ids)]

    def flush(self):
        # What is left, in order of length, so that the tiles of each call are alike.
        left = [(int(s), i, c) for s, q in self.queue.items() for i, c in q if len(i)]
        self.queue = {}
        left.sort(key=lambda x: x[0])
        ids = [i for _, i, _ in left]
        if not ids:
            return
        width = max(c.shape[1] for _, _, c in left)
        cand = np.concatenate([np.pad(c, ((0, 0), (0, width - c.shape[1])), constant_values=self.sentinel)
                               for _, _, c in left])
        steps = np.concatenate([np.full(len(i), s) for s, i, _ in left])
        ids = np.concatenate(ids)
        for start in range(0, len(ids), KERNEL_TILES):
            end = min(start + KERNEL_TILES, len(ids))
            self._run(ids[start:end], cand[start:end, :int(steps[end - 1]) * FACE_CHUNK])


def _compact(mask: np.ndarray, rows: np.ndarray, sentinel: int) -> tuple[np.ndarray, np.ndarray]:
    """Per row of mask (n, m), its True entries of rows (n, m) moved to the front: (count (n,), (n, max count))."""
    count = mask.sum(axis=1)
    ti, fi = np.nonzero(mask)
    first = np.cumsum(count) - count
    out = np.full((len(mask), max(1, int(count.max(initial=0)))), sentinel, np.int32)
    out[ti, np.arange(len(ti)) - first[ti]] = rows[ti, fi]
    return count, out


def backface_search(blocks: FaceBlocks, points, slack, tile_starts: Optional[np.ndarray] = None, tile: int = TILE,
                    progress: bool = False, desc: str = "backface search") -> tuple[np.ndarray, np.ndarray]:
    """For points (N, 3) in the unit frame and per-face slacks (F,): (squared float32 distance, face index) of the
    nearest face i with n_i·(p − a_i) ≤ slack_i, face −1 and inf if none; the same answer as
    `dmf.geometry.exact.backface_min` over all faces, up to float32 near-ties.

    `tile_starts`: the points are already in a spatially coherent order and these are the starts of their tiles
    (each at most `tile` points, e.g. from `grouped_tiles`); by default they are Morton-sorted and cut by
    `morton_tiles`. Memory: the points, a few (N,) arrays, and per call at most BLOCK_PAIRS opened faces."""
    P = np.ascontiguousarray(np.asarray(points, np.float32).reshape(-1, 3))
    N = len(P)
    if N == 0:
        return np.zeros(0, np.float32), np.zeros(0, np.int64)
    if tile_starts is None:
        order, starts = morton_tiles(P, tile)
    else:
        order, starts = np.arange(N), np.asarray(tile_starts, np.int64)
    length = np.diff(np.append(starts, N))
    if length.min() < 1 or length.max() > tile:
        raise ValueError("tile_starts must cut the points into tiles of 1 to `tile` points")
    nt = len(starts)
    lane = np.arange(tile)
    index = order[starts[:, None] + np.minimum(lane[None], length[:, None] - 1)]  # (nt, tile), padded by repeats
    tiles = P[index]
    slack_rows, sigma = _block_slack(blocks, slack)
    nb = blocks.lo.shape[1]
    B = blocks.block
    sentinel = len(blocks.face_id) - 1
    best = np.full((nt, tile), np.inf, np.float32)
    arg = np.full((nt, tile), -1, np.int32)
    nearest = _Nearest(tiles, blocks.cols, slack_rows, sentinel, best, arg)
    tlo, thi = tiles.min(axis=1), tiles.max(axis=1)
    faces = (blocks.cols[:, :nb * B].reshape(12, nb, B), slack_rows[:nb * B].reshape(nb, B), blocks.cone[8])
    block_geometry = (blocks.lo, blocks.hi, blocks.cone, sigma)
    bound = np.full(nt, np.inf, np.float32)

    def call_size(kb: int, total: int) -> int:
        # One shape per phase whatever the number of points, so that each compiles once per process (a
        # compilation costs far more than the padding of a small query).
        del total
        return _pow2(max(1, BLOCK_PAIRS // (kb * B)), 1)

    def boxes(ids, n):
        return jnp.asarray(_padded(tlo[ids], n)), jnp.asarray(_padded(thi[ids], n))

    def candidates(ids: np.ndarray, kb: int, size: int):
        lo_, hi_ = boxes(ids, size)
        k = min(kb + 1, nb)
        blk, Ls = _nearest_blocks(lo_, hi_, *block_geometry, k=k)
        U, lower = _tile_candidates(lo_, hi_, blk[:, :kb], Ls[:, :kb], *faces)
        blk, Ls, U, lower = (np.asarray(x)[:len(ids)] for x in jax.device_get((blk, Ls, U, lower)))
        # The opened blocks include those of the first bound, so U can only tighten.
        bound[ids] = np.minimum(bound[ids], U)
        mask = lower <= bound[ids][:, None, None]
        # An unopened block within U cannot happen with kb from the bound's count; kept as a safety net.
        over = (Ls[:, kb] - DIST_MARGIN <= bound[ids]) if k > kb else np.zeros(len(ids), bool)
        if over.any():
            candidates(ids[over], nb, call_size(nb, int(over.sum())))
        keep = ~over
        rows = blk[keep, :kb, None].astype(np.int32) * B + np.arange(B, dtype=np.int32)[None, None, :]
        count, cand = _compact(mask[keep].reshape(int(keep.sum()), -1), rows.reshape(int(keep.sum()), -1), sentinel)
        nearest.add(ids[keep], count, cand)

    # First the bound U of each tile from its nearest few blocks; then, grouped by how many blocks come within U,
    # the candidates; then the exact kernel on them.
    kb0 = min(KB_START, nb)
    size0 = call_size(kb0, nt)
    pending: dict[int, list] = {}
    need_all = np.zeros(nt, np.int64)
    starts_ = range(0, nt, size0)
    if progress:
        starts_ = tqdm(starts_, desc=desc, unit="call", leave=False)
    for start in starts_:
        ids = np.arange(start, min(start + size0, nt))
        lo_, hi_ = boxes(ids, size0)
        blk, Ls = _nearest_blocks(lo_, hi_, *block_geometry, k=kb0)
        U, lower = _tile_bound(lo_, hi_, blk, Ls, *faces)
        U, lower, blk, count = (np.asarray(x)[:len(ids)] for x in jax.device_get(
            (U, lower, blk, _blocks_within(lo_, hi_, U, *block_geometry))))
        bound[ids] = U
        done = count <= kb0  # every block within U was opened: the candidates are known
        if done.any():
            nd = int(done.sum())
            rows = blk[done, :, None] * B + np.arange(B, dtype=np.int32)[None, None, :]
            mask = lower[done] <= U[done, None, None]
            nearest.add(ids[done], *_compact(mask.reshape(nd, -1), rows.reshape(nd, -1), sentinel))
        ids, count = ids[~done], count[~done]
        need = np.minimum(2 ** np.ceil(np.log2(np.maximum(count, kb0))).astype(np.int64), nb)
        need_all[ids] = need
        for kb in np.unique(need):
            kb = int(kb)
            pending.setdefault(kb, []).append(ids[need == kb])
            queued = np.concatenate(pending[kb])
            n = call_size(kb, nt)
            if len(queued) >= n:
                full = len(queued) // n * n
                for s in range(0, full, n):
                    candidates(queued[s:s + n], kb, n)
                pending[kb] = [queued[full:]]
    for kb, parts in sorted(pending.items()):
        queued = np.concatenate(parts)
        n = call_size(kb, int(np.sum(need_all == kb)))
        for s in range(0, len(queued), n):
            candidates(queued[s:s + n], kb, n)
    nearest.flush()
    valid = lane[None] < length[:, None]
    out_d = np.empty(N, np.float32)
    out_f = np.empty(N, np.int64)
    flat = arg[valid]
    out_d[index[valid]] = best[valid]
    out_f[index[valid]] = np.where(flat >= 0, blocks.face_id[np.maximum(flat, 0)], -1)
    return out_d, out_f
