"""Radial-tangential lens distortion in PinholeCamera, checked against OpenCV."""

import cv2
import numpy as np
import pytest

from te_label.foundation.geometry import SE3, GeometryError, PinholeCamera
from te_label.stages.lift.project import frustum_cull, project_to_camera

# nuPlan-like: CAM_F0 of a nuPlan log has coefficients of this size (barrel, k1 ~ -0.36)
DIST = (-0.356, 0.172, -0.00213, 0.000464, -0.0509)
K = np.array([[1545.0, 0.0, 960.0], [0.0, 1545.0, 560.0], [0.0, 0.0, 1.0]])


def _cam(dist=DIST):
    return PinholeCamera.from_K("CAM_F0", K, 1920, 1080, SE3.identity(), distortion=dist)


def _points(n=2000, seed=0):
    rng = np.random.default_rng(seed)
    z = rng.uniform(2.0, 80.0, n)
    x = rng.uniform(-0.7, 0.7, n) * z
    y = rng.uniform(-0.4, 0.4, n) * z
    return np.column_stack([x, y, z])


def test_project_matches_cv2_projectPoints():
    cam = _cam()
    pts = _points()
    uv, z = cam.project_cam(pts)
    ref, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, np.array(DIST))
    np.testing.assert_allclose(uv, ref.reshape(-1, 2), atol=1e-8)
    np.testing.assert_allclose(z, pts[:, 2])
    # the distortion matters: ~11 px at (1300, 300), more towards the corners
    pin = PinholeCamera.from_K("CAM_F0", K, 1920, 1080, SE3.identity())
    shift = np.linalg.norm(uv - pin.project_cam(pts)[0], axis=1)
    assert shift.max() > 100


def test_undistort_matches_cv2_undistortPoints_and_roundtrips():
    cam = _cam()
    u, v = np.meshgrid(np.linspace(0, 1919, 49), np.linspace(0, 1079, 28))
    uv = np.column_stack([u.ravel(), v.ravel()])
    xy = cam.undistort_px(uv)
    ref = cv2.undistortPoints(
        uv.reshape(-1, 1, 2), K, np.array(DIST), None, None, None, (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-15)
    ).reshape(-1, 2)
    np.testing.assert_allclose(xy, ref, atol=1e-9)
    back, _ = cv2.projectPoints(np.column_stack([xy, np.ones(len(xy))]), np.zeros(3), np.zeros(3), K, np.array(DIST))
    np.testing.assert_allclose(back.reshape(-1, 2), uv, atol=1e-6)  # to convergence, also in the corners
    # OpenCV's default 5 iterations would leave a visible error in the corners (why te-label iterates)
    five = cv2.undistortPoints(uv.reshape(-1, 1, 2), K, np.array(DIST)).reshape(-1, 2)
    assert np.abs(five - ref).max() * K[0, 0] > 0.1


def test_box_center_lifted_at_known_depth_returns_the_point():
    cam = _cam()
    pts = _points(200, seed=1)
    uv, z = cam.project_cam(pts)
    ok = cam.in_image(uv)
    assert ok.sum() > 100
    np.testing.assert_allclose(cam.backproject(uv[ok], z[ok]), pts[ok], atol=1e-6)  # < 1 cm by far
    rays = cam.ray_dirs_cam(uv[ok])
    np.testing.assert_allclose(rays, pts[ok] / np.linalg.norm(pts[ok], axis=1, keepdims=True), atol=1e-9)


def test_none_is_the_pinhole_bit_for_bit():
    pts = _points(500, seed=2)
    a = PinholeCamera.from_K("C", K, 1920, 1080, SE3.identity())
    b = PinholeCamera.from_K("C", K, 1920, 1080, SE3.identity(), distortion=(0.0,) * 5)
    assert a.distortion is None and b.distortion is None  # zeros are the pinhole
    fx, cx = K[0, 0], K[0, 2]
    uv, _ = a.project_cam(pts)
    assert np.array_equal(uv[:, 0], fx * pts[:, 0] * (1.0 / pts[:, 2]) + cx)  # today's formula, bit for bit
    assert np.array_equal(uv, b.project_cam(pts)[0])
    assert np.array_equal(a.backproject(uv, pts[:, 2]), b.backproject(uv, pts[:, 2]))
    assert a.undistorted_region_px() == (0.0, 0.0, 1920.0, 1080.0)


def test_fold_back_and_behind_are_never_in_the_image():
    cam = _cam()
    # 58 deg off-axis (normalised radius 1.6, beyond the one-to-one radius ~1.28): the polynomial folds it
    # back to u ~ 1855, inside the image, where OpenCV would put it; and a point behind the camera
    far = np.array([[16.0, 0.0, 10.0], [1.0, 0.0, -5.0]])
    folded, _ = cv2.projectPoints(far[:1], np.zeros(3), np.zeros(3), K, np.array(DIST))
    assert 0 <= folded.reshape(2)[0] < 1920
    uv, _ = cam.project_cam(far)
    assert not cam.in_image(uv).any() and np.isnan(uv).all()
    assert cam.max_radius_sq < 2.0


def test_frustum_cull_stays_a_superset_with_distortion():
    cam = _cam()
    rng = np.random.default_rng(3)
    pts = np.column_stack([rng.uniform(-60, 60, 40000), rng.uniform(-20, 20, 40000), rng.uniform(-10, 90, 40000)])
    cam_SE3_lidar = SE3.identity()
    full = project_to_camera(pts, cam_SE3_lidar, cam, 1.0, cull=False)
    culled = project_to_camera(pts, cam_SE3_lidar, cam, 1.0)
    assert len(full) > 1000
    assert np.array_equal(np.sort(full.index), np.sort(culled.index))
    np.testing.assert_allclose(culled.uv_px, full.uv_px, atol=1e-9)
    # the pinhole frustum of the stored image would lose the corners of a barrel-distorted image
    pin = PinholeCamera.from_K("CAM_F0", K, 1920, 1080, SE3.identity())
    rows_pin = set(frustum_cull(pts, cam_SE3_lidar, pin, 1.0).tolist())
    assert not set(full.index.tolist()) <= rows_pin
    # a window of the image (a box): the points projecting into it are all kept
    region = (1500.0, 100.0, 1900.0, 400.0)
    in_region = full.in_box(*region)
    win = project_to_camera(pts, cam_SE3_lidar, cam, 1.0, region_px=region)
    assert set(full.index[in_region].tolist()) <= set(win.index.tolist()) and in_region.sum() > 20


@pytest.mark.parametrize("dist", [(1.0, 2.0), (np.nan, 0, 0, 0, 0)])
def test_bad_distortion_is_refused(dist):
    with pytest.raises(GeometryError, match="distortion must be 5 finite numbers"):
        _cam(dist)


def test_dense_ray_length_maps_turn_into_z_with_the_undistorted_ray():
    """A network sees the raw (distorted) image: its map is sampled at the raw pixel, and a ray-length value
    becomes z-depth with that pixel's undistorted ray."""
    from te_label.stages.depth.dense import DepthMap

    cam = _cam()
    h, w = 54, 96
    rows, cols = np.mgrid[0:h, 0:w]
    probe = DepthMap(np.ones((h, w), np.float32), is_z_depth=False, is_metric=True, source_width_px=1920, source_height_px=1080)
    centers = probe.cell_centers_px(cols.reshape(-1), rows.reshape(-1))
    ray_len = 20.0 / cam.ray_dirs_cam(centers)[:, 2]  # a wall 20 m ahead, as ray lengths
    m = DepthMap(
        ray_len.reshape(h, w).astype(np.float32), is_z_depth=False, is_metric=True, source_width_px=1920, source_height_px=1080
    )
    corner = centers[[0, w - 1, (h - 1) * w, h * w - 1, (h // 2) * w + w // 2]]
    np.testing.assert_allclose(m.sample_z(corner, cam), 20.0, rtol=1e-5)
    pin = PinholeCamera.from_K("CAM_F0", K, 1920, 1080, SE3.identity())
    assert np.abs(m.sample_z(corner[:4], pin) - 20.0).min() > 0.5  # the pinhole ray would be wrong there


def test_size_prior_inverts_the_distorted_box():
    """A box drawn around a face's distorted outline gives the face's depth back (the pixel length would not)."""
    from te_label.foundation.records import Box2D, Detection2D
    from te_label.stages.depth.size_prior import SizePriorDepth

    cam = _cam()
    prior = SizePriorDepth()
    t = np.linspace(-0.5, 0.5, 201)
    for z, nx, ny in ((20.0, 0.0, 0.0), (20.0, 0.5, -0.3), (40.0, -0.6, -0.3), (60.0, 0.55, 0.3), (30.0, -0.3, 0.1)):
        c = np.array([nx * z, ny * z, z])
        outline = (
            np.concatenate(
                [np.column_stack([t * 0.35, np.full_like(t, s * 0.45), np.zeros_like(t)]) for s in (-1, 1)]
                + [np.column_stack([np.full_like(t, s * 0.175), t * 0.9, np.zeros_like(t)]) for s in (-1, 1)]
            )
            + c
        )
        uv, _ = cv2.projectPoints(outline, np.zeros(3), np.zeros(3), K, np.array(DIST))
        uv = uv.reshape(-1, 2)
        box = Box2D(uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max())
        det = Detection2D("CAM_F0", box, 1, 0.9, "t")
        z_est = prior._depth_undistorted(det, cam)
        assert z_est == pytest.approx(z, rel=1e-3)
        if nx:
            assert prior.depth_of(det, cam.fx_px, cam.fy_px) > 1.03 * z  # the pinhole reading of the same box
