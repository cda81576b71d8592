"""dmf.geometry.shape2d on a disk and an annulus: SDF, boundary samples and medial field against closed forms,
and the bisection medial field against skimage's medial_axis radii."""
import numpy as np
import pytest

from dmf.errors import DmfInputError
from dmf.geometry import shape2d

SIZE = 200


def annulus_mask(r_out=80.0, r_in=40.0):
    yy, xx = np.mgrid[0:SIZE, 0:SIZE]
    c = (SIZE - 1) / 2.0
    d = np.hypot(xx - c, yy - c)
    return (d <= r_out) & (d >= r_in)


@pytest.fixture(scope="module")
def annulus():
    return shape2d.Silhouette(annulus_mask())


def polar(sil, points):
    """Radius in pixels from the image centre."""
    q = sil.normalization.to_mesh(points)
    c = (SIZE - 1) / 2.0
    return np.hypot(q[:, 0] - c, q[:, 1] - c)


def test_annulus_sdf_and_boundary(annulus):
    rng = np.random.default_rng(0)
    px = annulus.pixel
    x = rng.uniform(-0.6, 0.6, (4000, 2))
    r = polar(annulus, x)
    exact = np.maximum(np.abs(r - 60.0) - 20.0, -np.inf) * px  # |r − 60| − 20: negative inside the ring
    got = annulus.signed_distance(x)
    inside_image = np.all(np.abs(annulus.normalization.to_mesh(x) - (SIZE - 1) / 2) < SIZE / 2 - 1, axis=1)
    assert np.max(np.abs(got - exact)[inside_image]) < 1.2 * px
    pts, normals = annulus.sample_surface(2000, seed=0)
    rp = polar(annulus, pts)
    assert np.all(np.minimum(np.abs(rp - 80.5), np.abs(rp - 39.5)) < 1.0)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, rtol=1e-6)
    radial = annulus.normalization.to_mesh(pts) - (SIZE - 1) / 2
    radial /= np.linalg.norm(radial, axis=1, keepdims=True)
    cos = np.sum(radial * normals, axis=1)
    outer = rp > 60
    assert np.mean(cos[outer] > 0.9) > 0.95 and np.mean(cos[~outer] < -0.9) > 0.95  # outward normals


def test_annulus_medial_field_closed_form(annulus):
    rng = np.random.default_rng(1)
    px = annulus.pixel
    x = rng.uniform(-0.6, 0.6, (1500, 2))
    r = polar(annulus, x)
    m, inside = annulus.medial_field(x)
    ring = (r > 42) & (r < 78)
    hole = r < 37
    far = r > 83
    np.testing.assert_array_equal(inside[ring], True)
    # inside the ring M⁻ = (80 − 40)/2; inside the hole the spokes meet the centre: M⁺ = hole radius
    assert np.median(np.abs(m[ring] / px - 20.0)) < 1.5
    assert np.median(np.abs(m[hole] / px - 39.5)) < 1.5
    assert np.all(np.isinf(m[far]))


def test_bisection_field_agrees_with_skimage_medial_axis(annulus):
    skel, radii = annulus.skeleton()
    assert skel.shape[0] > 100
    np.testing.assert_allclose(np.median(radii / annulus.pixel), 20.0, atol=1.5)
    m, inside = annulus.medial_field(skel)
    assert np.median(np.abs(m - radii)) < 1.5 * annulus.pixel


def test_png_roundtrip_and_errors(tmp_path):
    path = tmp_path / "disk.png"
    shape2d.write_disk_png(path, size=96, radius_fraction=0.3)
    sil = shape2d.Silhouette.from_png(path)
    # largest extent 1: the disk's diameter is the extent, so the boundary sits at radius 0.5
    pts, _ = sil.sample_surface(500, seed=0)
    np.testing.assert_allclose(np.linalg.norm(pts, axis=1), 0.5, atol=2 * sil.pixel)
    m, inside = sil.medial_field(np.array([[0.1, 0.0], [0.0, -0.2], [0.9, 0.0]]))
    np.testing.assert_allclose(m[:2], 0.5, atol=2 * sil.pixel)
    assert inside[:2].all() and np.isinf(m[2])
    blank = tmp_path / "blank.png"
    import skimage.io

    skimage.io.imsave(str(blank), np.full((8, 8), 255, np.uint8), check_contrast=False)
    with pytest.raises(DmfInputError):
        shape2d.Silhouette.from_png(blank)
    with pytest.raises(DmfInputError):
        shape2d.load_mask(tmp_path / "missing.png")


def test_skeleton_is_the_same_on_every_call():
    """skimage's medial_axis breaks distance ties at random; the skeleton every 2D figure uses must not."""
    from skimage.draw import ellipse, polygon
    from skimage.morphology import medial_axis

    n = 64
    mask = np.zeros((n, n), bool)
    rr, cc = ellipse(n / 2, n / 2, n / 2.6, n / 3.7, rotation=0.5)
    mask[rr, cc] = True
    rr, cc = polygon([5, n // 2, n - 5], [5, n - 10, n // 3])
    mask[rr, cc] = True
    # The precondition: on this shape, skimage's tie-breaking does change the skeleton.
    assert len({medial_axis(mask, rng=i).tobytes() for i in range(5)}) > 1
    sil = shape2d.Silhouette(mask)
    first = sil.skeleton()
    for _ in range(5):
        again = sil.skeleton()
        np.testing.assert_array_equal(again[0], first[0])
        np.testing.assert_array_equal(again[1], first[1])
