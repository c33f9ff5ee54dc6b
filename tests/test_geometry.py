import numpy as np
import pytest

from te_label.foundation.geometry import SE3, GeometryError, PinholeCamera, quat_wxyz_to_rotation
from te_label.foundation.geometry.se3 import rotation_from_rpy


def test_quaternion_yaw_90_maps_x_to_y():
    q = [np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)]
    r = quat_wxyz_to_rotation(q)
    np.testing.assert_allclose(r @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def test_quaternion_roundtrip_and_normalisation():
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4)
        t = SE3.from_quat_wxyz(q * 3.0, [1, 2, 3])  # unnormalised input is normalised
        q_back = t.quat_wxyz()
        q_unit = q / np.linalg.norm(q) * np.sign(q[0])
        np.testing.assert_allclose(q_back, q_unit, atol=1e-9)


def test_compose_inverse_and_points():
    a_SE3_b = SE3(rotation_from_rpy(0.1, -0.2, 0.7), [1.0, -2.0, 0.5])
    b_SE3_c = SE3(rotation_from_rpy(-0.3, 0.05, -1.2), [0.2, 0.3, -4.0])
    a_SE3_c = a_SE3_b.compose(b_SE3_c)
    p_c = np.array([[1.0, 2.0, 3.0], [-5.0, 0.0, 10.0]])
    np.testing.assert_allclose(a_SE3_c.transform_points(p_c), a_SE3_b.transform_points(b_SE3_c.transform_points(p_c)))
    assert a_SE3_c.compose(a_SE3_c.inverse()).allclose(SE3.identity())
    np.testing.assert_allclose(a_SE3_c.matrix, a_SE3_b.matrix @ b_SE3_c.matrix)


@pytest.mark.parametrize(
    "rotation",
    [np.full((3, 3), np.nan), np.diag([1.0, 1.0, -1.0]), np.ones((3, 3)), np.zeros((3, 3))],
)
def test_invalid_rotation_is_refused(rotation):
    with pytest.raises(GeometryError):
        SE3(rotation, [0, 0, 0])


def test_zero_quaternion_is_refused():
    with pytest.raises(GeometryError, match="zero norm"):
        SE3.from_quat_wxyz([0, 0, 0, 0], [0, 0, 0])


def _cam():
    ego_SE3_cam = SE3(np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=float), [1.7, 0.0, 1.5])
    return PinholeCamera.from_K("CAM_FRONT", [[1266.4, 0, 816.3], [0, 1266.4, 491.5], [0, 0, 1]], 1600, 900, ego_SE3_cam)


def test_camera_project_backproject_roundtrip():
    cam = _cam()
    pts = np.array([[0.0, 0.0, 10.0], [2.0, -1.0, 25.0], [-3.0, 2.0, 60.0]])
    uv, z = cam.project_cam(pts)
    np.testing.assert_allclose(uv[0], [816.3, 491.5])
    np.testing.assert_allclose(cam.backproject(uv, z), pts, atol=1e-9)


def test_camera_axes_follow_opencv_in_ego():
    cam = _cam()
    # a point 20 m ahead of the camera and 2 m to the left (ego y+) lands left of the principal point
    p_ego = np.array([1.7 + 20.0, 2.0, 1.5])
    p_cam = cam.ego_SE3_cam.inverse().transform_points(p_ego)
    uv, z = cam.project_cam(p_cam)
    assert z[0] == pytest.approx(20.0)
    assert uv[0, 0] < cam.cx_px and uv[0, 1] == pytest.approx(cam.cy_px)


@pytest.mark.parametrize(
    "K",
    [
        [[0, 0, 0], [0, 0, 0], [0, 0, 1]],
        [[np.nan, 0, 800], [0, 1000, 450], [0, 0, 1]],
        [[1000, 0, 800], [0, 1000, 450], [0, 0, 0]],
        [[-1000, 0, 800], [0, 1000, 450], [0, 0, 1]],
    ],
)
def test_bad_intrinsics_are_refused(K):
    with pytest.raises(GeometryError):
        PinholeCamera.from_K("CAM_FRONT", K, 1600, 900, SE3.identity())
