"""StereoDepthRenderer and its pure functions: synthetic pairs, the scene, bad input."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from diagram.build import build_diagram
from diagram.cameras import camera_intrinsics
from diagram.ground_truth import ground_truth
from diagram.systems.stereo_frame import LEFT_FRAME, cloud_image
from diagram.systems.stereo_match import match_stereo
from diagram.systems.stereo_triangulate import disparity_to_xyz
from tests.conftest import bare_config

pytestmark = pytest.mark.timeout(300)


def _texture(h: int, w: int, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    acc = np.zeros((h, w), np.float32)
    for cells, weight in ((16, 0.6), (64, 1.0), (w // 3, 0.7)):
        small = rng.standard_normal((max(cells * h // w, 2), cells)).astype(np.float32)
        acc += weight * cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    acc = (acc - acc.mean()) / acc.std()
    grey = np.clip(128 + 45 * acc, 0, 255).astype(np.uint8)
    return np.repeat(grey[:, :, None], 3, axis=2)


@pytest.mark.parametrize("options", [{"mode": "sgbm3way"}, {"coarse_to_fine": True}],
                         ids=["full", "coarse_to_fine"])
@pytest.mark.parametrize("d", [20.0, 33.5, 47.25])
def test_synthetic_shifted_plane_recovers_its_disparity_within_a_quarter_pixel(d, options):
    h, w = 240, 400
    big = _texture(h, w + 80)
    # Left pixel u sees texture(u); the right camera sees that point at u - d, so right pixel
    # u' sees texture(u' + d) (sampled sub-pixel).
    xs = np.arange(w, dtype=np.float32)[None, :].repeat(h, 0)
    ys = np.arange(h, dtype=np.float32)[:, None].repeat(w, 1)
    left = cv2.remap(big, xs, ys, cv2.INTER_CUBIC)
    right = cv2.remap(big, xs + np.float32(d), ys, cv2.INTER_CUBIC)
    disp = match_stereo(left, right, 64, block_size=5, **options)
    inner = disp[10:-10, 80:-10]
    ok = np.abs(inner - d) <= 0.25
    print(f"d={d} {options}: {ok.mean():.1%} within 0.25 px, {np.isfinite(inner).mean():.1%} "
          f"valid")
    assert ok.mean() >= 0.95


def _slanted_plane_pair(h: int = 240, w: int = 400):
    """A textured plane whose disparity d = 30.2 + 0.004·u + 0.006·v px takes every fractional
    part across the image (left pixel u sees texture(u); the right camera sees that point at
    u - d), and its true disparity per left pixel."""
    big = _texture(h, w + 120, seed=5)
    u = np.arange(w, dtype=np.float32)[None, :].repeat(h, 0)
    v = np.arange(h, dtype=np.float32)[:, None].repeat(w, 1)
    a, b, c = 0.004, 0.006, 30.2
    left = cv2.remap(big, u, v, cv2.INTER_CUBIC)
    right = cv2.remap(big, (u + c + b * v) / np.float32(1 - a), v, cv2.INTER_CUBIC)
    return left, right, c + a * u + b * v


def test_refinement_removes_pixel_locking_on_a_slanted_plane():
    left, right, truth = _slanted_plane_pair()
    inner = (slice(10, -10), slice(80, -10))
    true_hist = np.histogram(truth[inner] % 1, 10, (0, 1))[0] / truth[inner].size
    seen = {}
    for name, iterations in (("sgbm", 0), ("refined", 1)):
        d = match_stereo(left, right, 64, block_size=5, refine_iterations=iterations)[inner]
        ok = np.isfinite(d)
        err = np.abs(d - truth[inner])[ok]
        hist = np.histogram(d[ok] % 1, 10, (0, 1))[0] / ok.sum()
        seen[name] = (ok.mean(), np.mean(err <= 0.25), 0.5 * np.abs(hist - true_hist).sum())
        print(f"{name}: valid {ok.mean():.1%}, within 0.25 px {seen[name][1]:.1%}, fractional "
              f"parts {np.round(hist, 3)}, distance to the truth's {seen[name][2]:.3f}")
    (_, sgbm_within, sgbm_tv), (valid, within, tv) = seen["sgbm"], seen["refined"]
    assert valid >= 0.99
    assert within >= 0.98 and within >= sgbm_within + 0.05
    # Fractional parts as flat as the truth's: SGBM's pile up near whole pixels.
    assert sgbm_tv > 0.3
    assert tv < 0.1


def test_uniform_pair_gives_nan_almost_everywhere():
    grey = np.full((200, 320, 3), 140, np.uint8)
    disp = match_stereo(grey, grey.copy(), 64)
    assert np.isnan(disp).mean() > 0.99


def test_disparity_to_xyz_inverts_the_pinhole():
    d = np.full((4, 6), 10.0, np.float32)
    d[0, 0] = np.nan
    xyz = disparity_to_xyz(d, fx=500.0, fy=500.0, cx=2.5, cy=1.5, baseline=0.1)
    assert np.isnan(xyz[0, 0]).all()
    np.testing.assert_allclose(xyz[1, 3], [(3 - 2.5) * 5 / 500, (1 - 1.5) * 5 / 500, 5.0],
                               rtol=1e-6)
    rgba = cloud_image(xyz, np.zeros((4, 6, 3), np.uint8))
    assert tuple(rgba[0, 0]) == (255, 0, 0, 255)


@pytest.mark.parametrize("kwargs, fragment", [
    ({"right": np.zeros((10, 90, 3), np.uint8)}, "differ in size"),
    ({"left": np.zeros((20, 100, 3), np.float32)}, "dtype float32"),
    ({"left": np.zeros((20, 100), np.uint8)}, "shape (20, 100)"),
    ({"num_disparities": 20}, "num_disparities=20"),
    ({"num_disparities": 0}, "num_disparities=0"),
    ({"num_disparities": -16}, "num_disparities=-16"),
])
def test_bad_input_raises_value_error_naming_the_value(kwargs, fragment):
    left = kwargs.get("left", np.zeros((20, 100, 3), np.uint8))
    right = kwargs.get("right", np.zeros((20, 100, 3), np.uint8))
    with pytest.raises(ValueError) as e:
        match_stereo(left, right, kwargs.get("num_disparities", 16))
    assert fragment in str(e.value)


# ------------------------------------------------------------------------------- in the scene
def _stereo_diagram(neck: float | None = None):
    cfg = bare_config()
    cfg = cfg.__class__(**{**cfg.__dict__, "with_stereo": True})
    if neck is not None:
        cfg = cfg.with_overrides(pose={"joints": {**cfg.pose.joints, "neck_ry": neck}})
    built = build_diagram(cfg)
    context = built.create_context()
    return built, context


def _truth(built, context, X_WC):
    """Ground-truth depth and labels of a camera at X_WC (the cloud's capture pose)."""
    return ground_truth(built.render_scene_graph, context, built.config.stereo, X_WC)


def test_wheel_and_shifter_handle_points_lie_within_1cm_of_ground_truth_and_cloud_is_stamped():
    built, context = _stereo_diagram()
    sim = Simulator(built.diagram, context)
    sim.AdvanceTo(0.35)
    stereo = built.systems["stereo"]
    frame = stereo.frame(stereo.GetMyContextFromRoot(context))
    assert frame.cloud.header.frame_id == LEFT_FRAME
    assert frame.cloud.header.stamp == pytest.approx(0.3)      # the 10 Hz capture at 0.3 s
    z_true, labels = _truth(built, context, frame.X_WC)     # as seen at capture time
    k = camera_intrinsics(built.config.stereo)
    from models.geometry import shifter_handle_center

    for body in ("steering_wheel", "shifter"):
        mask = labels == int(built.plant.GetBodyByName(body).index())
        # Silhouette pixels mix surface and background in both truth and stereo: leave 2 px.
        mask = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        valid = mask & np.isfinite(frame.cloud.xyz[..., 2]) & np.isfinite(z_true)
        v, u = np.nonzero(valid)
        zt = z_true[valid]
        p_true = np.stack([(u - k.cx) * zt / k.fx, (v - k.cy) * zt / k.fy, zt], axis=1)
        if body == "shifter":     # the handle, not the thin lever under it
            p_W = (frame.X_WC.rotation().matrix() @ p_true.T).T + frame.X_WC.translation()
            on_handle = np.linalg.norm(p_W - shifter_handle_center(), axis=1) < 0.04
            valid[v[~on_handle], u[~on_handle]] = False
            p_true = p_true[on_handle]
        assert valid.sum() > 200, f"{body}: only {valid.sum()} valid stereo points"
        err = np.linalg.norm(frame.cloud.xyz[valid] - p_true, axis=1)
        print(f"{body}: {valid.sum()} points, median {np.median(err) * 1000:.2f} mm, "
              f"p90 {np.percentile(err, 90) * 1000:.2f} mm")
        assert np.percentile(err, 90) < 0.01


def test_moving_the_neck_moves_the_cameras_and_the_cloud():
    seen = []
    for neck in (0.75, 0.95):
        built, context = _stereo_diagram(neck)
        Simulator(built.diagram, context).AdvanceTo(0.05)
        stereo = built.systems["stereo"]
        frame = stereo.frame(stereo.GetMyContextFromRoot(context))
        _, labels = _truth(built, context, frame.X_WC)
        mask = (labels == int(built.plant.GetBodyByName("shifter").index())) & np.isfinite(
            frame.cloud.xyz[..., 2])
        p_C = np.median(frame.cloud.xyz[mask], axis=0)
        p_W = frame.X_WC.multiply(p_C.astype(float))
        seen.append((frame.X_WC, p_C, p_W))
    (X0, c0, w0), (X1, c1, w1) = seen
    assert not X0.IsNearlyEqualTo(X1, 1e-3), "the camera did not move with the neck"
    print("shifter in camera:", c0, c1, "in world:", w0, w1)
    assert np.linalg.norm(c0 - c1) > 0.03, "the cloud did not move in the camera frame"
    assert np.linalg.norm(w0 - w1) < 0.01, "the shifter moved in the world frame"


def test_pipelined_matching_is_deterministic_and_keeps_the_capture_stamp():
    cfg = bare_config(stereo={"width": 640, "height": 360})
    cfg = cfg.__class__(**{**cfg.__dict__, "with_stereo": True})
    clouds = []
    for pipelined in (True, True, False):
        built = build_diagram(cfg, pipelined_stereo=pipelined)
        context = built.create_context()
        Simulator(built.diagram, context).AdvanceTo(0.55)
        stereo = built.systems["stereo"]
        clouds.append(stereo.frame(stereo.GetMyContextFromRoot(context)).cloud)
    first, second, synchronous = clouds
    np.testing.assert_array_equal(first.xyz, second.xyz)      # NaNs in the same places too
    assert first.header.stamp == pytest.approx(0.4)           # published one period late
    assert synchronous.header.stamp == pytest.approx(0.5)


def test_match_stereo_with_the_pair_alone_matches_as_the_system_does():
    from pydrake.math import RigidTransform

    from diagram.config import StereoConfig
    from diagram.systems.stereo_frame import compute_frame

    h, w = 240, 400
    big = _texture(h, w + 80, seed=3)
    xs = np.arange(w, dtype=np.float32)[None, :].repeat(h, 0)
    ys = np.arange(h, dtype=np.float32)[:, None].repeat(w, 1)
    left = cv2.remap(big, xs, ys, cv2.INTER_CUBIC)
    right = cv2.remap(big, xs + np.float32(30.5), ys, cv2.INTER_CUBIC)
    cfg = StereoConfig(width=w, height=h)
    frame = compute_frame(0, 0.0, left, right, RigidTransform(), camera_intrinsics(cfg), cfg)
    alone = match_stereo(left, right)
    assert np.isfinite(alone).mean() > 0.5
    np.testing.assert_array_equal(alone, frame.cloud.disparity)


# ------------------------------------------------------------------------------- cheaper frames
def test_percentile_equals_numpys_to_the_bit():
    from diagram.systems.stereo_match import percentile

    rng = np.random.default_rng(7)
    for n in (1, 2, 5, 20001, 300000):
        for values in (rng.standard_normal(n).astype(np.float32),
                       rng.integers(0, 5, n).astype(np.float32), rng.random(n)):
            for q in (0.0, 20.0, 50.0, 99.9, 100.0):
                assert percentile(values, q) == float(np.percentile(values, q)), (n, q)


def test_coarse_to_fine_cloud_matches_drakes_depth_render_at_640x360():
    """The option's cloud against Drake's depth render of the capture pose, on the textured
    bodies, beside the full-resolution default in the same scene: as dense within 5 points,
    its median |Δz| within 0.5 % of depth and 1.5x the default's; its tail is wider (measured:
    median 0.37 % against 0.29 %, p90 2.1 % against 0.99 %), bounded at 2.5 %."""
    seen = {}
    for c2f in (False, True):
        cfg = bare_config(stereo={"width": 640, "height": 360, "coarse_to_fine": c2f})
        cfg = cfg.__class__(**{**cfg.__dict__, "with_stereo": True})
        built = build_diagram(cfg)
        context = built.create_context()
        Simulator(built.diagram, context).Initialize()
        stereo = built.systems["stereo"]
        frame = stereo.frame(stereo.GetMyContextFromRoot(context))
        z_true, labels = _truth(built, context, frame.X_WC)
        mask = np.zeros(labels.shape, bool)
        for body in ("dashboard", "steering_wheel"):
            mask |= labels == int(built.plant.GetBodyByName(body).index())
        mask = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        mask &= np.isfinite(z_true) & (z_true > 0)
        mask[:, :cfg.stereo.min_disparity + cfg.stereo.num_disparities] = False
        z = frame.cloud.xyz[..., 2]
        valid = mask & np.isfinite(z)
        rel = np.abs(z[valid] - z_true[valid]) / z_true[valid]
        seen[c2f] = (valid.sum() / mask.sum(), float(np.median(rel)),
                     float(np.percentile(rel, 90)))
        print(f"coarse_to_fine={c2f}: valid {seen[c2f][0]:.1%}, median |dz|/z "
              f"{seen[c2f][1]:.3%}, p90 {seen[c2f][2]:.3%}")
    (v0, med0, _), (v1, med1, p90) = seen[False], seen[True]
    assert v1 >= v0 - 0.05
    assert med1 <= 0.005 and med1 <= 1.5 * med0
    assert p90 <= 0.025


@pytest.mark.parametrize("kwargs, fragment", [
    ({"coarse_to_fine": "yes"}, "coarse_to_fine='yes'"),
    ({"refine_iterations": -1}, "refine_iterations=-1 must be an integer >= 0"),
    ({"coarse_to_fine": True, "num_disparities": 48, "min_disparity": 0},
     "half-resolution width 30 must exceed its search range, 32 disparities"),
])
def test_bad_coarse_to_fine_options_raise_value_error_naming_the_value_and_limit(kwargs,
                                                                                fragment):
    img = np.zeros((40, 60, 3), np.uint8)
    with pytest.raises(ValueError) as e:
        match_stereo(img, img, **{"num_disparities": 16, **kwargs})
    assert fragment in str(e.value)


def test_a_bad_stereo_config_fails_when_the_diagram_is_built():
    cfg = bare_config(stereo={"width": 120, "height": 80, "coarse_to_fine": True})
    cfg = cfg.__class__(**{**cfg.__dict__, "with_stereo": True})
    with pytest.raises(ValueError,
                       match="half-resolution width 60 must exceed its search range, 64"):
        build_diagram(cfg)
