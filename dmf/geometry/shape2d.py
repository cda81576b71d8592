"""2D silhouettes (PNG): the mask, its signed distance, boundary samples and the ground-truth medial field.

- The shape is the dark region of the colour channels (the shapes2d convention).
- Pixel frame: q = (column, H − 1 − row), pixel centres at integers, y up. The normalisation maps q to
  normalised units exactly like a mesh's: centre at the median boundary vertex, largest extent 1.
- Φ: the signed Euclidean distance transform (scipy.ndimage.distance_transform_edt) at pixel centres,
  shifted by half a pixel so the zero level lies between inside and outside pixels, and bilinearly
  interpolated.
- Boundary: skimage.measure.find_contours at level 0.5, resampled by arc length; normals point outwards.
- Medial field: the same shrinking-ball bisection along the spoke as for meshes (docs/algorithms.md §1), with the
  distance to the boundary polyline (a KD-tree on the densely resampled contour) as the distance query.
  ``skeleton()`` gives skimage.morphology.medial_axis's pixel skeleton and radii; the tests check the
  bisection field against it.
"""
from __future__ import annotations

import pathlib

import numpy as np
import skimage.io
from scipy import ndimage
from scipy.spatial import cKDTree
from skimage import measure
from skimage.morphology import medial_axis

from dmf.atomic import atomic_path
from dmf.errors import DmfInputError
from dmf.geometry.mesh import Normalization


def load_mask(path) -> np.ndarray:
    """Boolean mask (rows, cols), True inside (dark pixels)."""
    try:
        img = np.asarray(skimage.io.imread(str(path)))
    except Exception as e:  # noqa: BLE001 - any reader failure is a bad input file
        raise DmfInputError(f"{path}: cannot read the PNG ({type(e).__name__})") from None
    if img.ndim == 3:
        img = img[..., :3].mean(axis=-1)
    if img.ndim != 2:
        raise DmfInputError(f"{path}: expected a grey or colour image, got shape {img.shape}")
    scale = 255.0 if img.dtype == np.uint8 else float(np.max(img)) or 1.0
    mask = img / scale < 0.5
    if not mask.any() or mask.all():
        raise DmfInputError(f"{path}: the silhouette is empty or fills the whole image")
    return mask


class Silhouette:
    """Exact-as-the-pixels geometry of a 2D silhouette, in normalised units (a `dmf.geometry.Geometry`)."""

    dim = 2
    has_backface = False

    def __init__(self, mask: np.ndarray, path: str | None = None):
        self.path = path
        self.name = pathlib.Path(path).stem if path else "silhouette"
        self.mask = np.asarray(mask, bool)
        rows, cols = self.mask.shape
        inside = ndimage.distance_transform_edt(self.mask)
        outside = ndimage.distance_transform_edt(~self.mask)
        # Pixel-centre distances to the nearest pixel of the other side; the boundary is half a pixel away.
        self._sdf_pixels = np.where(self.mask, -(inside - 0.5), outside - 0.5)
        padded = np.pad(self.mask.astype(np.float64), 1)  # closes contours that touch the image border
        contours = measure.find_contours(padded, 0.5)
        if not contours:
            raise DmfInputError(f"{path}: no boundary found in the silhouette")
        polylines = [self._to_frame(c - 1.0) for c in contours]
        verts = np.concatenate(polylines)
        center = np.median(verts, axis=0)
        extent = float(np.max(verts.max(axis=0) - verts.min(axis=0)))
        self.normalization = Normalization(center=center, scale=1.0 / extent)
        self.pixel = 1.0 / extent  # one pixel in normalised units
        self._segments = [self.normalization.to_normalized(p) for p in polylines]
        self.lo = self.normalization.to_normalized(verts).min(axis=0)
        self.hi = self.normalization.to_normalized(verts).max(axis=0)
        dense, _ = self._resample(spacing=0.25 * self.pixel)
        self._tree = cKDTree(dense)

    @classmethod
    def from_png(cls, path) -> "Silhouette":
        return cls(load_mask(path), path=str(path))

    def _to_frame(self, rc: np.ndarray) -> np.ndarray:
        rows = self.mask.shape[0]
        return np.stack([rc[:, 1], (rows - 1) - rc[:, 0]], axis=1).astype(np.float64)

    def _from_frame(self, q: np.ndarray) -> np.ndarray:
        rows = self.mask.shape[0]
        return np.stack([(rows - 1) - q[:, 1], q[:, 0]], axis=0)  # (2, N) row, col for map_coordinates

    def bounds(self, pad: float = 0.0):
        return self.lo - pad, self.hi + pad

    def _resample(self, spacing: float, rng: np.random.Generator | None = None):
        """Points along every contour at the given arc-length spacing (random offsets if rng), and tangents."""
        points, tangents = [], []
        for poly in self._segments:
            seg = np.diff(poly, axis=0)
            length = np.linalg.norm(seg, axis=1)
            keep = length > 0
            a, seg, length = poly[:-1][keep], seg[keep], length[keep]
            cum = np.concatenate([[0.0], np.cumsum(length)])
            n = max(int(cum[-1] / spacing), 1)
            s = (np.arange(n) + (rng.uniform() if rng is not None else 0.5)) * (cum[-1] / n)
            k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(length) - 1)
            t = ((s - cum[k]) / length[k])[:, None]
            points.append(a[k] + t * seg[k])
            tangents.append(seg[k] / length[k][:, None])
        return np.concatenate(points), np.concatenate(tangents)

    def sample_surface(self, n: int, seed: int):
        """n boundary points, uniform in arc length, with outward unit normals."""
        rng = np.random.default_rng(seed)
        total = sum(float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) for p in self._segments)
        pts, _ = self._resample(spacing=total / (4 * n), rng=rng)
        # The contour of a binary mask is a staircase; its segment normals are off by up to 45°. The
        # gradient of the distance transform over a few pixels is the smoother, outward normal.
        h = 2.0 * self.pixel
        grad = np.stack([self.signed_distance(pts + h * e) - self.signed_distance(pts - h * e)
                         for e in np.eye(2)], axis=1)
        normals = grad / np.maximum(np.linalg.norm(grad, axis=1, keepdims=True), 1e-12)
        idx = rng.choice(pts.shape[0], n, replace=pts.shape[0] < n)
        return pts[idx], normals[idx]

    def signed_distance(self, points) -> np.ndarray:
        """Φ by bilinear interpolation of the signed distance transform (clamped at the image border)."""
        q = self.normalization.to_mesh(np.asarray(points, np.float64))
        rc = self._from_frame(q)
        d = ndimage.map_coordinates(self._sdf_pixels, rc, order=1, mode="nearest")
        # Outside the image the transform is clamped; add the distance to the image to stay a bound.
        rows, cols = self.mask.shape
        over = np.maximum(np.maximum(-rc, rc - np.array([[rows - 1], [cols - 1]])), 0.0)
        d = d + np.linalg.norm(over, axis=0)
        return d * self.pixel

    def boundary_distance(self, points) -> tuple[np.ndarray, np.ndarray]:
        """Unsigned distance to the boundary polyline, and the closest boundary point."""
        dist, idx = self._tree.query(np.asarray(points, np.float64))
        return dist, self._tree.data[idx]

    def medial_field(self, points, cap: float = np.inf, iterations: int = 30):
        """(M, inside): M by bisection along the spoke; ∞ (or cap) where the spoke never meets the axis."""
        x = np.asarray(points, np.float64)
        phi = self.signed_distance(x)
        inside = phi < 0
        dist, p = self.boundary_distance(x)
        u = x - p
        u = u / np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-12)
        # On the pixel staircase x − p can be off the true normal by tens of degrees, which makes the
        # ball leave the shape early (a convex part would get a finite M⁺). Where they roughly agree,
        # the spoke is the smoothed distance-transform gradient instead, and p is moved onto it.
        h = self.pixel
        g = np.stack([self.signed_distance(x + h * e) - self.signed_distance(x - h * e) for e in np.eye(2)], axis=1)
        g = np.sign(phi)[:, None] * g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)
        agree = np.sum(g * u, axis=1) > np.cos(np.radians(30.0))
        u = np.where(agree[:, None], g, u)
        p = np.where(agree[:, None], x - dist[:, None] * u, p)
        # The tolerance follows the resolution (docs/findings.md F1: ~1e-3 of the size), plus 1% of the radius: a spoke
        # a few degrees off the true normal (pixel staircase) makes a large ball poke through by r(1 − cos θ).
        tol = 1.5 * self.pixel
        rel = 0.01
        far = 4.0 if not np.isfinite(cap) else float(cap)
        lo = dist.copy()
        hi = np.full_like(lo, far)
        unbounded = self.boundary_distance(p + hi[:, None] * u)[0] >= hi * (1 - rel) - tol
        for _ in range(iterations):
            mid = 0.5 * (lo + hi)
            ok = self.boundary_distance(p + mid[:, None] * u)[0] >= mid * (1 - rel) - tol
            lo = np.where(ok, mid, lo)
            hi = np.where(ok, hi, mid)
        m = np.where(unbounded, cap, lo)
        return m, inside

    def skeleton(self) -> tuple[np.ndarray, np.ndarray]:
        """skimage's interior medial axis: skeleton pixel centres and radii, in normalised units."""
        # medial_axis breaks ties between equal distances at random (fresh OS entropy by default): a fixed
        # generator makes the skeleton, and every figure measured against it, the same on every run.
        skel, dist = medial_axis(self.mask, return_distance=True, rng=0)
        rows, cols = np.nonzero(skel)
        q = self._to_frame(np.stack([rows, cols], axis=1).astype(np.float64))
        return self.normalization.to_normalized(q), dist[rows, cols] * self.pixel

    def backface_distance(self, points) -> np.ndarray:
        raise DmfInputError("a 2D silhouette has no backface distance")

    def surface_polylines(self) -> list[np.ndarray]:
        return list(self._segments)


def write_disk_png(path, size: int = 128, radius_fraction: float = 0.3) -> None:
    """A black disk on white (for tests and demos)."""
    yy, xx = np.mgrid[0:size, 0:size]
    c = (size - 1) / 2.0
    disk = (xx - c) ** 2 + (yy - c) ** 2 <= (radius_fraction * size) ** 2
    img = np.where(disk, 0, 255).astype(np.uint8)
    with atomic_path(pathlib.Path(path), suffix=".png") as tmp:
        skimage.io.imsave(str(tmp), img, check_contrast=False)
