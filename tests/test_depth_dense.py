"""Dense depth maps: sampling (center, inner-box median, ray length), the float16 cache; the frustum cull; config checks."""

import numpy as np
import pytest

from te_label.foundation.errors import ConfigError
from te_label.foundation.geometry import SE3, PinholeCamera
from te_label.foundation.geometry.se3 import rotation_from_rpy
from te_label.foundation.records import Box2D, Detection2D
from te_label.pipeline import load_config
from te_label.stages.depth.dense import DepthMap, DepthMapCache, sample_boxes
from te_label.stages.lift.project import project_to_camera

CAM = PinholeCamera("CAM_FRONT", 1266.4, 1266.4, 816.3, 491.5, 1600, 900, SE3.identity())


def _plane_map(h=45, w=80, a=20.0, b=0.25, c=-0.1):
    rows, cols = np.mgrid[0:h, 0:w]
    return DepthMap(a + b * cols + c * rows, True, True, 1600, 900), (a, b, c)


def test_bilinear_sampling_is_exact_on_a_plane_and_hits_cell_centers():
    m, (a, b, c) = _plane_map()
    rng = np.random.default_rng(0)
    uv = rng.uniform([20, 20], [1580, 880], (500, 2))  # away from the clamped border
    col, row = uv[:, 0] * 80 / 1600 - 0.5, uv[:, 1] * 45 / 900 - 0.5
    np.testing.assert_allclose(m.sample(uv), a + b * col + c * row, rtol=0, atol=1e-5)  # the map is float32
    # the image point at the center of cell (row 7, col 30) reads exactly that cell
    center = m.cell_centers_px(np.array([30]), np.array([7]))
    assert m.sample(center)[0] == pytest.approx(float(m.depth_m[7, 30]), abs=1e-9)


def test_inner_box_median_ignores_the_box_border():
    d = np.full((90, 160), 60.0)  # background (a building)
    d[40:50, 70:80] = 20.0  # the element: 10x10 cells
    m = DepthMap(d, True, True, 1600, 900)  # 10 image px per cell
    # a box 16x16 cells around the element: 60% background in the box, none in its inner half
    box = Box2D(670, 370, 830, 530)
    det = Detection2D("CAM_FRONT", box, 1)
    (ref,) = sample_boxes(m, CAM, [det], "center", 0.5)
    assert ref.center_depth_m == pytest.approx(20.0) and ref.box_depth_m == pytest.approx(20.0)
    assert m.inner_box_median_z(box, CAM, 1.0) == pytest.approx(60.0)  # the whole box: the background wins
    (ref_med,) = sample_boxes(m, CAM, [det], "box-median", 0.5)
    assert ref_med.depth_m == ref_med.box_depth_m
    # a box smaller than a cell still reads the cell it falls in
    tiny = Detection2D("CAM_FRONT", Box2D(741, 441, 744, 444), 1)
    (ref_tiny,) = sample_boxes(m, CAM, [tiny], "box-median", 0.5)
    assert ref_tiny.box_depth_m == 20.0 and ref_tiny.depth_m == 20.0
    # the inner box overlapping cells of both surfaces: the median of the overlapped cells
    straddle = Box2D(785, 445, 815, 455)  # inner box x 792.5-807.5: cells 79 (element) and 80 (background)
    assert m.inner_box_median_z(straddle, CAM, 0.5) == pytest.approx(40.0)
    d[:] = np.nan
    assert DepthMap(d, True, True, 1600, 900).inner_box_median_z(box, CAM, 0.5) is None  # no valid value


def test_ray_length_maps_are_sampled_as_z_depth():
    m = DepthMap(np.full((45, 80), 50.0), False, True, 1600, 900)  # every ray is 50 m long
    corner = Detection2D("CAM_FRONT", Box2D(20, 20, 120, 120), 1)
    (ref,) = sample_boxes(m, CAM, [corner], "center", 0.5)
    ray = CAM.ray_dirs_cam(np.array([corner.box.center_px]))[0]
    assert ref.is_z_depth and ref.center_depth_m == pytest.approx(50.0 * ray[2])
    assert ref.center_depth_m < 49.0  # far off-axis: z-depth is well below the ray length
    p = CAM.backproject(np.array([corner.box.center_px]), np.array([ref.center_depth_m]))[0]
    assert np.linalg.norm(p) == pytest.approx(50.0)
    assert ref.box_depth_m == pytest.approx(50.0 * ray[2], rel=2e-3)  # per-cell conversion, median near the center


def test_cache_round_trip_is_float16_and_keyed(tmp_path):
    rng = np.random.default_rng(1)
    m = DepthMap(rng.uniform(1, 90, (90, 160)), True, True, 1600, 900)
    cache = DepthMapCache(tmp_path, "depth-anything-abc")
    path = cache.save("nuscenes", "tok1", "CAM_FRONT", m)
    assert path == tmp_path / "nuscenes" / "depth-anything-abc" / "tok1.CAM_FRONT.npz"
    back = cache.load("nuscenes", "tok1", "CAM_FRONT")
    assert back is not None and (back.source_width_px, back.source_height_px) == (1600, 900) and back.is_metric
    np.testing.assert_array_equal(back.depth_m, m.float16_rounded().depth_m)
    assert np.abs(back.depth_m - m.depth_m).max() <= 90 * 2**-11  # float16: 11 significant bits
    assert path.stat().st_size < m.depth_m.size * 2 + 1024  # no bigger than raw float16
    assert cache.load("nuscenes", "tok1", "CAM_FRONT_LEFT") is None
    path.write_bytes(b"truncated")
    assert cache.load("nuscenes", "tok1", "CAM_FRONT") is None  # unreadable: recomputed, never an error
    assert not list(path.parent.glob(".*"))


def _sweep(n, seed, dtype):
    rng = np.random.default_rng(seed)
    az, r = rng.uniform(-np.pi, np.pi, n), rng.uniform(0.3, 90, n)
    pts = np.stack([r * np.cos(az), r * np.sin(az), rng.uniform(-2, 8, n), rng.uniform(0, 255, n), np.zeros(n)], axis=1)
    return pts.astype(dtype)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_frustum_cull_selects_the_same_points_as_the_plain_projection(dtype):
    cam_SE3_lidar = SE3(np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]) @ rotation_from_rpy(0.02, -0.01, 0.03), [0.01, -0.3, -0.9])
    pts = _sweep(60_000, 3, dtype)
    plain = project_to_camera(pts, cam_SE3_lidar, CAM, 1.0, cull=False)
    culled = project_to_camera(pts, cam_SE3_lidar, CAM, 1.0)
    assert len(plain) > 1000
    np.testing.assert_array_equal(culled.index, plain.index)
    np.testing.assert_allclose(culled.uv_px, plain.uv_px, rtol=0, atol=1e-9)
    np.testing.assert_allclose(culled.depth_m, plain.depth_m, rtol=0, atol=1e-12)
    # culling to a window keeps every point of every box inside it
    boxes = [(600, 300, 700, 420), (1000, 350, 1100, 500)]
    window = project_to_camera(pts, cam_SE3_lidar, CAM, 1.0, region_px=(600, 300, 1100, 500), keep_points_cam=True)
    assert len(window) < len(plain) / 3
    for b in boxes:
        np.testing.assert_array_equal(window.index[window.in_box(*b)], plain.index[plain.in_box(*b)])
    np.testing.assert_allclose(window.points_cam_m[:, 2], window.depth_m)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_cull_to_the_boxes_keeps_every_point_of_every_box(dtype):
    """``boxes_px``: a coarse grid of cells in float32 drops points between the boxes, never one inside a box."""
    rng = np.random.default_rng(11)
    cam_SE3_lidar = SE3(np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]) @ rotation_from_rpy(0.02, -0.01, 0.03), [0.01, -0.3, -0.9])
    boxes = [
        (float(x), float(y), float(x + w), float(y + h))
        for x, y, w, h in zip(*rng.uniform([0, 0, 1, 1], [1500, 800, 90, 90], (40, 4)).T)
    ]
    boxes += [(0.0, 0.0, 6.0, 9.0), (1590.0, 880.0, 1600.0, 900.0), (799.5, 400.25, 800.5, 401.0)]  # corners, a 1 px box
    # the sweep plus points exactly on the boxes' edges and corners, near and far (ties of the box test)
    edge_uv = np.array([[x, y] for b in boxes for x in (b[0], b[2]) for y in (b[1], b[3], 0.5 * (b[1] + b[3]))])
    edge_uv = np.clip(edge_uv, 0.0, [1599.999, 899.999])
    edge_z = rng.choice([1.0 + 1e-6, 2.0, 35.0, 89.0], len(edge_uv))
    on_edges = cam_SE3_lidar.inverse().transform_points(CAM.backproject(edge_uv, edge_z))
    sweep = _sweep(60_000, 5, dtype)
    extra = np.concatenate([on_edges, np.zeros((len(on_edges), 2))], axis=1).astype(dtype)
    pts = np.concatenate([sweep, extra])
    plain = project_to_camera(pts, cam_SE3_lidar, CAM, 1.0, cull=False)
    culled = project_to_camera(pts, cam_SE3_lidar, CAM, 1.0, boxes_px=boxes)
    region = project_to_camera(pts, cam_SE3_lidar, CAM, 1.0, region_px=(0.0, 0.0, 1600.0, 900.0))
    assert len(culled) < len(region) / 3  # most points between the boxes are gone
    hits = 0
    for got, want in zip(culled.in_boxes(boxes), plain.in_boxes(boxes)):
        np.testing.assert_array_equal(culled.index[got], plain.index[want])
        np.testing.assert_allclose(culled.uv_px[got], plain.uv_px[want], rtol=0, atol=1e-9)
        hits += len(want)
    assert hits > 200


def test_points_on_the_frustum_border_are_kept_exactly():
    # points that project right at the image border / near plane: the cull must not drop the kept ones
    uv = np.array([[0.001, 0.001], [1599.999, 899.999], [0.0005, 450.0], [800.0, 899.9999], [3.0, 3.0]])
    z = np.array([1.001, 30.0, 80.0, 2.0, 1.0 + 1e-9])
    for dtype in (np.float32, np.float64):
        pts = CAM.backproject(uv, z).astype(dtype)
        plain = project_to_camera(pts, SE3.identity(), CAM, 1.0, cull=False)
        culled = project_to_camera(pts, SE3.identity(), CAM, 1.0)
        np.testing.assert_array_equal(culled.index, plain.index)
        assert len(plain) >= 4


def test_depth_and_fusion_options_are_checked_at_load():
    base = {"out": "/x", "dataroot": "/d", "openlanev2": "/o"}
    with pytest.raises(ConfigError, match="unknown depth backend 'midas'"):
        load_config(None, {**base, "depth": {"backend": "midas"}})
    with pytest.raises(ConfigError, match="lidar-median or lidar-cluster"):
        load_config(None, {**base, "depth": {"backend": "none"}})  # the default rule needs a reference
    cfg = load_config(None, {**base, "depth": {"backend": "none"}, "fusion": {"method": "lidar-cluster", "cluster_eps_m": 0.4}})
    assert cfg.fusion.cluster_eps_m == 0.4
    # where maps are cached does not change the labels' configuration hash; whether they are cached does
    a = load_config(None, {**base, "depth": {"cache_dir": "/c1"}}).config_hash()
    b = load_config(None, {**base, "depth": {"cache_dir": "/c2"}}).config_hash()
    c = load_config(None, base).config_hash()
    assert a == b != c


class _Gradient:
    """A test-only dense backend: depth grows with the image row (10 m at the top, 50 m at the bottom)."""

    @staticmethod
    def make(max_batch):
        from te_label.stages.depth.dense import DenseDepthBackend

        class Gradient(DenseDepthBackend):
            name = "gradient"
            model_key = "gradient"

            def predict_maps(self, images, views):
                rows = np.linspace(10, 50, 9)[:, None] * np.ones((9, 16))
                return [DepthMap(rows, True, True, img.shape[1], img.shape[0]) for img in images]

        b = Gradient()
        b.max_batch = max_batch
        return b


def _two_camera_frame(tmp_path):
    from PIL import Image

    from te_label.foundation.records import CameraView, Frame, FrameKey

    path = tmp_path / "img.jpg"
    Image.new("RGB", (160, 90), (90, 90, 90)).save(path)
    views = tuple(
        CameraView(PinholeCamera(name, 120.0, 120.0, 80.0, 45.0, 160, 90, SE3.identity()), path, "img.jpg", 0, SE3.identity())
        for name in ("CAM_FRONT", "CAM_FRONT_LEFT", "CAM_BACK")
    )
    return Frame(FrameKey("nuscenes", "l", "s", "st", "tok", 0), views)


@pytest.mark.parametrize("max_batch, calls", [(8, 1), (1, 2)])
def test_cameras_with_boxes_go_through_the_network_together(tmp_path, max_batch, calls):
    from te_label.stages.lift import FusionParams, lift_frame

    frame = _two_camera_frame(tmp_path)
    backend = _Gradient.make(max_batch)
    dets = [
        Detection2D("CAM_FRONT", Box2D(70, 5, 90, 15), 1, te_id="top"),
        Detection2D("CAM_FRONT_LEFT", Box2D(70, 75, 90, 85), 5, te_id="bottom"),
    ]  # CAM_BACK has no box
    tes = lift_frame(frame, dets, backend, FusionParams(), None)
    assert backend.network_calls == calls and backend.images_predicted == 2  # CAM_BACK never ran
    top, bottom = tes
    assert top.reference_depth_m < 20 < 40 < bottom.reference_depth_m and top.depth_source == "mono"
    assert lift_frame(frame, [], backend, FusionParams(), None) == [] and backend.images_predicted == 2
