"""The transform store in the robot's scene: time travel while the neck moves."""

from __future__ import annotations

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from diagram.build import build_diagram
from diagram.scene import FRAME_TREE
from diagram.systems.transform_buffer import ExtrapolationError, TransformError
from diagram.types import Header, PointStamped
from tests.conftest import bare_config

pytestmark = pytest.mark.timeout(300)

CAMERA = "left_camera_optical_frame"


def _scanning():
    cfg = bare_config(neck_scan={"enabled": True, "amplitude": 0.25, "period": 2.0})
    built = build_diagram(cfg)
    context = built.create_context()
    return built, context, Simulator(built.diagram, context)


def _truth_X_PC(built, context):
    plant = built.plant
    pc = plant.GetMyContextFromRoot(context)
    return plant.GetFrameByName("pelvis").CalcPoseInWorld(pc).inverse() @ plant.GetFrameByName(
        CAMERA).CalcPoseInWorld(pc)


def test_store_records_every_named_frame_of_the_tree():
    built, context, sim = _scanning()
    sim.AdvanceTo(0.5)
    store = built.systems["transforms"]
    buffer = store.transforms_output_port().Eval(store.GetMyContextFromRoot(context))
    for child, (parent, _) in FRAME_TREE.items():
        assert buffer.can_transform(parent, child, 0.25), (parent, child)
    assert set(FRAME_TREE) <= set(buffer.frames())


def test_point_stamped_at_t0_transformed_later_uses_the_pose_at_t0():
    built, context, sim = _scanning()
    t0, t1 = 1.0, 1.5            # the neck sweeps 0.25 rad at 0.5 Hz: it moves a lot in 0.5 s
    sim.AdvanceTo(t0)
    X_PC_t0 = _truth_X_PC(built, context)
    p_C = np.array([0.05, -0.02, 0.6])     # a point 0.6 m in front of the camera
    point = PointStamped(Header(t0, CAMERA), p_C, 1)
    sim.AdvanceTo(t1)
    X_PC_t1 = _truth_X_PC(built, context)
    store = built.systems["transforms"]
    buffer = store.transforms_output_port().Eval(store.GetMyContextFromRoot(context))
    moved = buffer.transform_point(point, "pelvis")
    assert moved.header.stamp == t0 and moved.header.frame_id == "pelvis"
    truth_t0 = X_PC_t0.multiply(p_C)
    wrong_t1 = X_PC_t1.multiply(p_C)
    err = np.linalg.norm(moved.point - truth_t0)
    gap = np.linalg.norm(wrong_t1 - truth_t0)
    print(f"error against the pose at t0: {err * 1000:.4f} mm; using the pose at t1 instead "
          f"would be off by {gap * 1000:.1f} mm")
    assert err < 1e-3
    assert gap > 0.02


def test_a_stamp_older_than_the_cache_is_an_extrapolation_error_not_a_crash():
    cfg = bare_config(transforms={"cache_duration": 2.0})
    built = build_diagram(cfg)
    context = built.create_context()
    sim = Simulator(built.diagram, context)
    sim.AdvanceTo(3.0)
    store = built.systems["transforms"]
    buffer = store.transforms_output_port().Eval(store.GetMyContextFromRoot(context))
    point = PointStamped(Header(0.5, CAMERA), np.array([0.0, 0.0, 0.5]), 1)
    with pytest.raises(ExtrapolationError) as e:
        buffer.transform_point(point, "pelvis")
    message = str(e.value)
    assert "0.5" in message and "pelvis" in message and CAMERA in message
    assert isinstance(e.value, TransformError) and isinstance(e.value, LookupError)
    sim.AdvanceTo(3.5)                                    # the simulation goes on
    assert context.get_time() == pytest.approx(3.5)
