"""TransformBuffer (interpolation, chains, caches, errors) and the StampedTransformStore system."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydrake.common.eigen_geometry import AngleAxis, Quaternion
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import FixedOffsetFrame, RevoluteJoint, SpatialInertia
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, EventStatus
from pydrake.systems.primitives import LogVectorOutput

from diagram.systems.transform_buffer import (
    STAMP_TOLERANCE,
    ConnectivityError,
    ExtrapolationError,
    FrameNotFoundError,
    TransformBuffer,
    TransformError,
)
from diagram.systems.transform_store import StampedTransformStore
from diagram.types import Header, PointStamped

TOL = 1e-12


def assert_same_pose(actual: RigidTransform, expected: RigidTransform, tol: float = TOL) -> None:
    np.testing.assert_allclose(actual.translation(), expected.translation(), rtol=0, atol=tol)
    np.testing.assert_allclose(
        actual.rotation().matrix(), expected.rotation().matrix(), rtol=0, atol=tol
    )


def rz(angle: float, p=(0.0, 0.0, 0.0)) -> RigidTransform:
    return RigidTransform(RotationMatrix.MakeZRotation(angle), np.asarray(p, dtype=float))


def axis_angle(axis, angle: float, p=(0.0, 0.0, 0.0)) -> RigidTransform:
    axis = np.asarray(axis, dtype=float)
    return RigidTransform(
        RotationMatrix(AngleAxis(angle, axis / np.linalg.norm(axis))), np.asarray(p, dtype=float)
    )


def chain_buffer() -> TransformBuffer:
    """world -> a -> b and world -> c, each sampled at 0, 1, 2 s."""
    buf = TransformBuffer()
    for t in (0.0, 1.0, 2.0):
        buf.set_transform("world", "a", t, rz(0.1 * t, (1.0 + t, 0.0, 0.0)))
        buf.set_transform("a", "b", t, axis_angle((1, 1, 0), 0.2 + 0.3 * t, (0.0, 2.0, t)))
        buf.set_transform("world", "c", t, axis_angle((0, 1, 1), -0.4 * t, (0.0, -t, 3.0)))
    return buf


# ---------------------------------------------------------------------------------------------
# Interpolation and sample hits


@pytest.mark.timeout(60)
def test_half_way_between_two_samples_interpolates_translation_and_slerps_rotation():
    buf = TransformBuffer()
    buf.set_transform("world", "a", 0.0, axis_angle((1, 2, 3), 0.0, (0.0, 0.0, 0.0)))
    buf.set_transform("world", "a", 2.0, axis_angle((1, 2, 3), 1.2, (2.0, 4.0, -6.0)))
    assert_same_pose(buf.lookup("world", "a", 1.0), axis_angle((1, 2, 3), 0.6, (1.0, 2.0, -3.0)))
    assert_same_pose(buf.lookup("world", "a", 0.5), axis_angle((1, 2, 3), 0.3, (0.5, 1.0, -1.5)))


@pytest.mark.timeout(60)
def test_slerp_takes_the_shortest_arc():
    buf = TransformBuffer()
    buf.set_transform("world", "a", 0.0, rz(3.0))
    buf.set_transform("world", "a", 1.0, rz(-3.0))  # 0.283 rad away through pi, not 6 rad
    assert_same_pose(buf.lookup("world", "a", 0.5), rz(math.pi))


@pytest.mark.timeout(60)
def test_slerp_of_tiny_rotations_is_accurate():
    buf = TransformBuffer()
    buf.set_transform("world", "a", 0.0, rz(1e-9))
    buf.set_transform("world", "a", 1.0, rz(3e-9))
    assert_same_pose(buf.lookup("world", "a", 0.25), rz(1.5e-9), tol=1e-15)


@pytest.mark.timeout(60)
def test_lookup_exactly_at_a_sample_returns_that_sample():
    buf = TransformBuffer()
    samples = {t: axis_angle((0.3, -1, 2), 0.7 * t, (t, -2 * t, 0.1)) for t in (0.0, 0.5, 1.5)}
    for t, X in samples.items():
        buf.set_transform("world", "a", t, X)
    for t, X in samples.items():
        got = buf.lookup("world", "a", t)
        np.testing.assert_array_equal(got.translation(), X.translation())
        assert_same_pose(got, X, tol=1e-15)


@pytest.mark.timeout(60)
def test_equal_stamp_replaces_the_sample():
    buf = TransformBuffer()
    buf.set_transform("world", "a", 1.0, rz(0.0, (1, 0, 0)))
    buf.set_transform("world", "a", 1.0, rz(0.5, (2, 0, 0)))
    assert_same_pose(buf.lookup("world", "a", 1.0), rz(0.5, (2, 0, 0)))
    assert list(buf.stamps("world", "a")) == [1.0]


@pytest.mark.timeout(60)
def test_a_stamp_within_the_tolerance_of_a_sample_is_that_sample():
    buf = TransformBuffer()
    X1 = axis_angle((0.3, -1, 2), 0.7, (0.1, -0.2, 0.3))
    buf.set_transform("world", "a", 0.1, rz(0.2, (1, 0, 0)))
    buf.set_transform("world", "a", 0.3, X1)
    half = STAMP_TOLERANCE / 2
    for t in (0.3 - half, 0.1 + 0.2, 0.3 + half):  # 0.1 + 0.2 == 0.30000000000000004
        got = buf.lookup("world", "a", t)
        np.testing.assert_array_equal(got.translation(), X1.translation())
        np.testing.assert_array_equal(got.rotation().matrix(), X1.rotation().matrix())
    assert buf.can_transform("world", "a", 0.1 - half)
    assert not buf.can_transform("world", "a", 0.3 + 3 * STAMP_TOLERANCE)
    X2 = rz(-0.4, (5, 6, 7))
    buf.set_transform("world", "a", 0.1 + 0.2, X2)  # the same instant: replaces the pose
    assert list(buf.stamps("world", "a")) == [0.1, 0.3]  # and keeps the stamp held
    np.testing.assert_array_equal(buf.lookup("world", "a", 0.3).translation(), X2.translation())


@pytest.mark.timeout(60)
def test_a_late_sample_is_inserted_in_time_order_and_interpolated_around():
    buf = TransformBuffer()
    buf.set_transform("world", "a", 0.0, axis_angle((1, 2, 3), 0.0, (0.0, 0.0, 0.0)))
    buf.set_transform("world", "a", 2.0, axis_angle((1, 2, 3), 1.2, (2.0, 4.0, -6.0)))
    buf.set_transform("world", "a", 1.0, axis_angle((1, 2, 3), 0.2, (10.0, 0.0, 0.0)))  # late
    assert list(buf.stamps("world", "a")) == [0.0, 1.0, 2.0]
    assert buf.time_range("world", "a") == (0.0, 2.0)
    assert_same_pose(buf.lookup("world", "a", 1.0), axis_angle((1, 2, 3), 0.2, (10.0, 0, 0)))
    assert_same_pose(buf.lookup("world", "a", 0.5), axis_angle((1, 2, 3), 0.1, (5.0, 0, 0)))
    assert_same_pose(buf.lookup("world", "a", 1.5), axis_angle((1, 2, 3), 0.7, (6.0, 2.0, -3.0)))
    assert_same_pose(buf.lookup("world", "a"), axis_angle((1, 2, 3), 1.2, (2.0, 4.0, -6.0)))


@pytest.mark.timeout(60)
def test_latest_lookup_uses_the_oldest_newest_stamp_of_the_chain():
    buf = TransformBuffer()
    for t in (0.0, 1.0, 2.0, 3.0, 4.0, 5.0):
        buf.set_transform("world", "a", t, rz(0.1 * t, (t, 0, 0)))
    for t in (0.0, 1.5, 3.0):
        buf.set_transform("a", "b", t, rz(0.2 * t, (0, t, 0)))
    assert buf.latest_common_time("world", "b") == 3.0
    assert_same_pose(buf.lookup("world", "b"), buf.lookup("world", "b", 3.0))
    assert_same_pose(buf.lookup("world", "a"), rz(0.5, (5.0, 0, 0)))


# ---------------------------------------------------------------------------------------------
# Chains and static frames


@pytest.mark.timeout(60)
def test_chain_goes_up_to_the_common_ancestor_and_down():
    buf = chain_buffer()
    t = 1.25
    X_wa = buf.lookup("world", "a", t)
    X_ab = buf.lookup("a", "b", t)
    X_wc = buf.lookup("world", "c", t)
    expected_bc = (X_wa @ X_ab).inverse() @ X_wc
    assert_same_pose(buf.lookup("b", "c", t), expected_bc)
    assert_same_pose(buf.lookup("c", "b", t), expected_bc.inverse())
    assert_same_pose(buf.lookup("world", "b", t), X_wa @ X_ab)
    assert_same_pose(buf.lookup("b", "world", t), (X_wa @ X_ab).inverse())


@pytest.mark.timeout(60)
def test_same_frame_is_identity_and_unknown_same_frame_is_not_found():
    buf = chain_buffer()
    assert_same_pose(buf.lookup("b", "b", 1.0), RigidTransform())
    assert_same_pose(buf.lookup("world", "world"), RigidTransform())
    with pytest.raises(FrameNotFoundError):
        buf.lookup("nowhere", "nowhere")


@pytest.mark.timeout(60)
def test_static_frame_is_valid_at_every_stamp():
    buf = chain_buffer()
    X_b_cam = axis_angle((1, 0, 0), -math.pi / 2, (0.1, 0.0, 0.05))
    buf.set_static_transform("b", "cam", X_b_cam)
    assert buf.is_static("b", "cam")
    assert buf.time_range("b", "cam") == (-math.inf, math.inf)
    assert_same_pose(buf.lookup("b", "cam", 1e6), X_b_cam)
    assert_same_pose(buf.lookup("cam", "b"), X_b_cam.inverse())
    assert buf.latest_common_time("b", "cam") is None
    assert buf.latest_common_time("world", "cam") == 2.0
    t = 0.4
    assert_same_pose(buf.lookup("world", "cam", t), buf.lookup("world", "b", t) @ X_b_cam)
    new_value = rz(0.3)
    buf.set_static_transform("b", "cam", new_value)  # a static edge may be republished
    assert_same_pose(buf.lookup("b", "cam"), new_value)


# ---------------------------------------------------------------------------------------------
# Pruning and storage


@pytest.mark.timeout(60)
def test_samples_older_than_cache_duration_are_dropped():
    buf = TransformBuffer(cache_duration=1.0)
    for k in range(7):
        buf.set_transform("world", "a", 0.5 * k, rz(0.0, (k, 0, 0)))
    assert buf.time_range("world", "a") == (2.0, 3.0)
    with pytest.raises(ExtrapolationError):
        buf.lookup("world", "a", 1.9)
    assert_same_pose(buf.lookup("world", "a", 2.25), rz(0.0, (4.5, 0, 0)))
    buf.set_transform("world", "a", 100.0, rz(0.0, (9, 0, 0)))  # keeps at least this sample
    assert buf.time_range("world", "a") == (100.0, 100.0)
    assert_same_pose(buf.lookup("world", "a"), rz(0.0, (9, 0, 0)))


@pytest.mark.timeout(60)
def test_ring_stops_growing_at_what_cache_duration_needs():
    buf = TransformBuffer(cache_duration=1.0)
    for k in range(5000):
        buf.set_transform("world", "a", 0.01 * k, rz(0.001 * k, (k, 0, 0)))
    cache = buf._cache["a"]
    assert len(cache) in (100, 101)
    assert len(cache.chunks) <= len(cache) // cache.CHUNK + 2
    t = 0.01 * 4950 + 0.003
    expected = rz(0.001 * (4950 + 0.3), (4950.3, 0, 0))
    assert_same_pose(buf.lookup("world", "a", t), expected, tol=1e-9)


@pytest.mark.timeout(60)
def test_deepcopy_is_independent_of_the_original():
    buf = chain_buffer()
    buf.set_static_transform("b", "cam", rz(0.2))
    clone = copy.deepcopy(buf)
    assert clone._cache["a"] is buf._cache["a"]  # the immutable histories are shared, not copied
    assert clone.frames() == buf.frames()
    assert_same_pose(clone.lookup("c", "cam", 1.5), buf.lookup("c", "cam", 1.5))
    buf.set_transform("world", "a", 3.0, rz(1.0))
    buf.set_static_transform("b", "cam", rz(0.9))
    buf.set_transform("world", "new", 3.0, rz(1.0))
    assert clone.time_range("world", "a") == (0.0, 2.0)
    assert_same_pose(clone.lookup("b", "cam"), rz(0.2))
    assert not clone.has_frame("new")


# ---------------------------------------------------------------------------------------------
# Errors


@pytest.mark.timeout(60)
def test_stamp_before_oldest_or_after_newest_is_an_extrapolation_error():
    buf = TransformBuffer()
    buf.set_transform("world", "pelvis", 0.0, rz(0.0))
    buf.set_transform("world", "pelvis", 20.0, rz(0.0))
    buf.set_transform("pelvis", "head", 2.0, rz(0.0))
    buf.set_transform("pelvis", "head", 12.0, rz(0.0))
    buf.set_static_transform("head", "left_camera_optical_frame", rz(0.0))
    for stamp in (1.234, 12.5):
        with pytest.raises(ExtrapolationError) as info:
            buf.lookup("pelvis", "left_camera_optical_frame", stamp)
        message = str(info.value)
        assert "'left_camera_optical_frame'" in message and "'pelvis'" in message
        assert f"t={stamp:.3f} s" in message
        assert "pelvis->head holds [2.000, 12.000] s" in message
        assert info.value.available == (2.0, 12.0)
        assert info.value.edge == ("pelvis", "head")
        assert isinstance(info.value, TransformError) and isinstance(info.value, LookupError)


@pytest.mark.timeout(60)
def test_extrapolation_message_adds_decimals_when_three_do_not_tell_times_apart():
    buf = TransformBuffer()
    buf.set_transform("world", "a", 1.0, rz(0.0))
    buf.set_transform("world", "a", 2.0, rz(0.0))
    with pytest.raises(ExtrapolationError, match=r"t=2\.000100 s.*\[1\.000000, 2\.000000\]"):
        buf.lookup("a", "world", 2.0001)


@pytest.mark.timeout(60)
def test_latest_lookup_on_edges_that_do_not_overlap_is_an_extrapolation_error():
    buf = TransformBuffer()
    buf.set_transform("world", "a", 0.0, rz(0.0))
    buf.set_transform("world", "a", 1.0, rz(0.0))
    buf.set_transform("a", "b", 5.0, rz(0.0))
    with pytest.raises(ExtrapolationError, match=r"'b' into 'world' at latest common t=1\.000 s"):
        buf.lookup("world", "b")


@pytest.mark.timeout(60)
def test_unknown_frame_is_frame_not_found():
    buf = chain_buffer()
    with pytest.raises(FrameNotFoundError) as info:
        buf.lookup("world", "r_hand", 1.5)
    message = str(info.value)
    assert "'r_hand'" in message and "'world'" in message and "t=1.500 s" in message
    assert isinstance(info.value, TransformError)


@pytest.mark.timeout(60)
def test_frames_in_disconnected_trees_are_a_connectivity_error():
    buf = chain_buffer()
    buf.set_transform("map", "odom", 1.0, rz(0.0))
    with pytest.raises(ConnectivityError) as info:
        buf.lookup("b", "odom", 1.0)
    message = str(info.value)
    assert "'odom'" in message and "'b'" in message and "t=1.000 s" in message
    assert "'map'" in message and "'world'" in message


@pytest.mark.timeout(60)
def test_a_stamp_older_than_the_cache_keeps_is_refused_naming_both_stamps():
    buf = TransformBuffer(cache_duration=1.0)
    buf.set_transform("world", "a", 2.5, rz(0.0))
    buf.set_transform("world", "a", 1.5, rz(0.0))  # late but still inside the cache: kept
    expected = r"stamp=1\.4 s on edge world->a .* newest held \(2\.5 s\) .*cache_duration=1\.0"
    with pytest.raises(ValueError, match=expected):
        buf.set_transform("world", "a", 1.4, rz(0.0))
    assert list(buf.stamps("world", "a")) == [1.5, 2.5]


@pytest.mark.timeout(60)
def test_a_child_keeps_its_one_parent_and_loops_are_refused():
    buf = chain_buffer()
    with pytest.raises(ValueError, match="already has parent 'a'"):
        buf.set_transform("c", "b", 3.0, rz(0.0))
    with pytest.raises(ValueError, match="loop"):
        buf.set_transform("b", "world", 3.0, rz(0.0))
    with pytest.raises(ValueError, match="static"):
        buf.set_static_transform("world", "a", rz(0.0))
    with pytest.raises(ValueError, match="finite"):
        buf.set_transform("world", "a", math.nan, rz(0.0))


@pytest.mark.timeout(60)
def test_can_transform_answers_as_lookup_would():
    buf = chain_buffer()
    buf.set_transform("map", "odom", 1.0, rz(0.0))
    assert buf.can_transform("b", "c")
    assert buf.can_transform("b", "c", 0.0)
    assert buf.can_transform("b", "c", 2.0)
    assert not buf.can_transform("b", "c", 2.0001)
    assert not buf.can_transform("b", "c", -0.5)
    assert not buf.can_transform("b", "r_hand")
    assert not buf.can_transform("b", "odom", 1.0)


@pytest.mark.timeout(60)
def test_transform_point_uses_the_points_stamp_and_keeps_its_seq():
    buf = chain_buffer()
    p_B = np.array([0.3, -0.2, 1.1])
    point = PointStamped(header=Header(stamp=1.5, frame_id="b"), point=p_B, seq=7)
    moved = buf.transform_point(point, "c")
    assert moved.header == Header(stamp=1.5, frame_id="c")
    assert moved.seq == 7
    np.testing.assert_allclose(moved.point, buf.lookup("c", "b", 1.5) @ p_B, rtol=0, atol=TOL)
    too_old = PointStamped(header=Header(stamp=-1.0, frame_id="b"), point=p_B, seq=8)
    with pytest.raises(ExtrapolationError):
        buf.transform_point(too_old, "c")


# ---------------------------------------------------------------------------------------------
# Properties on random trees


def random_pose(draw) -> RigidTransform:
    q = np.array(draw(st.lists(st.floats(-1, 1), min_size=4, max_size=4)))
    if np.linalg.norm(q) < 1e-3:
        q = np.array([1.0, 0.0, 0.0, 0.0])
    p = np.array(draw(st.lists(st.floats(-5, 5), min_size=3, max_size=3)))
    return RigidTransform(Quaternion(q / np.linalg.norm(q)), p)


@st.composite
def random_trees(draw):
    """A connected tree over frames f0..fn, every dynamic edge holding samples covering [0, 10]."""
    n = draw(st.integers(2, 7))
    buf = TransformBuffer(cache_duration=100.0)
    for i in range(1, n):
        parent = f"f{draw(st.integers(0, i - 1))}"
        if draw(st.booleans()) and draw(st.booleans()):
            buf.set_static_transform(parent, f"f{i}", random_pose(draw))
            continue
        inner = draw(st.lists(st.floats(0.0, 10.0), max_size=4))
        for t in sorted({0.0, 10.0, *inner}):
            buf.set_transform(parent, f"f{i}", t, random_pose(draw))
    frames = st.sampled_from(buf.frames())
    return buf, draw(frames), draw(frames), draw(frames), draw(st.floats(0.0, 10.0))


@pytest.mark.timeout(60)
@settings(derandomize=True, database=None, deadline=None, max_examples=200)
@given(random_trees())
def test_lookup_there_and_back_is_identity(case):
    buf, a, b, _, t = case
    assert_same_pose(buf.lookup(a, b, t) @ buf.lookup(b, a, t), RigidTransform(), tol=1e-9)


@pytest.mark.timeout(60)
@settings(derandomize=True, database=None, deadline=None, max_examples=200)
@given(random_trees())
def test_lookups_compose_through_any_middle_frame(case):
    buf, a, b, c, t = case
    assert_same_pose(buf.lookup(a, c, t), buf.lookup(a, b, t) @ buf.lookup(b, c, t), tol=1e-9)


@pytest.mark.timeout(60)
@settings(derandomize=True, database=None, deadline=None, max_examples=200)
@given(
    steps=st.lists(st.sampled_from([0.0, 0.1, 0.25, 0.7, 3.0]), min_size=1, max_size=60),
    duration=st.sampled_from([0.5, 1.0, 2.0]),
)
def test_ring_holds_what_a_plain_list_model_holds(steps, duration):
    """Random stamp sequences (repeats, jumps, wraps, growth) against a list reference."""
    buf = TransformBuffer(cache_duration=duration)
    model: list[tuple[float, float]] = []  # (stamp, x)
    t = 0.0
    for k, dt in enumerate(steps):
        t += dt
        buf.set_transform("world", "a", t, rz(0.0, (k, 0, 0)))
        if model and model[-1][0] == t:
            model[-1] = (t, k)
        else:
            model.append((t, k))
        model = [(s, x) for s, x in model if s >= t - duration - STAMP_TOLERANCE]
        assert list(buf.stamps("world", "a")) == [s for s, _ in model]
    for s, x in model:
        assert buf.lookup("world", "a", s).translation()[0] == x


@pytest.mark.timeout(60)
@settings(derandomize=True, database=None, deadline=None, max_examples=200)
@given(
    order=st.lists(st.integers(0, 400), min_size=1, max_size=200, unique=True).flatmap(
        st.permutations),
    duration=st.sampled_from([2.0, 8.0, 100.0]),
)
def test_samples_in_any_order_are_held_as_a_sorted_list_model_holds_them(order, duration):
    """Stamps k / 10 arriving shuffled (many landing in full chunks) against a sorted model."""
    buf = TransformBuffer(cache_duration=duration)
    model: dict[float, int] = {}  # stamp -> x
    for k in order:
        t = k / 10
        newest = max(model, default=-math.inf)
        if t < newest - duration - STAMP_TOLERANCE:
            with pytest.raises(ValueError, match="older than the edge keeps"):
                buf.set_transform("world", "a", t, rz(0.0, (k, 0, 0)))
            continue
        buf.set_transform("world", "a", t, rz(0.0, (k, 0, 0)))
        model[t] = k
        newest = max(model)
        model = {s: x for s, x in model.items() if s >= newest - duration - STAMP_TOLERANCE}
        assert list(buf.stamps("world", "a")) == sorted(model)
    chunks = buf._cache["a"].chunks
    assert all(0 < len(chunk) <= 2 * buf._cache["a"].CHUNK for chunk in chunks)
    held = sorted(model.items())
    for s, x in held:
        assert buf.lookup("world", "a", s).translation()[0] == x
    for (s0, x0), (s1, x1) in zip(held, held[1:], strict=False):
        mid = buf.lookup("world", "a", (s0 + s1) / 2).translation()[0]
        assert mid == pytest.approx((x0 + x1) / 2, abs=1e-9)


# ---------------------------------------------------------------------------------------------
# The system


def two_link_plant() -> tuple[MultibodyPlant, dict]:
    """Two bodies on revolute joints (z then y) with a tool frame welded to the second."""
    plant = MultibodyPlant(time_step=0.001)
    inertia = SpatialInertia.SolidBoxWithMass(1.0, 0.1, 0.1, 0.1)
    link1 = plant.AddRigidBody("link1", inertia)
    link2 = plant.AddRigidBody("link2", inertia)
    tip = plant.AddFrame(
        FixedOffsetFrame("link1_tip", link1.body_frame(), RigidTransform([0.5, 0, 0]))
    )
    plant.AddJoint(RevoluteJoint("j1", plant.world_frame(), link1.body_frame(), [0, 0, 1]))
    plant.AddJoint(RevoluteJoint("j2", tip, link2.body_frame(), [0, 1, 0]))
    plant.AddFrame(
        FixedOffsetFrame("tool", link2.body_frame(), axis_angle((1, 0, 0), 0.4, (0.3, 0, 0.1)))
    )
    plant.Finalize()
    tree = {"link1": ("world", "link1"), "link2": ("link1", "link2"), "tool": ("link2", "tool")}
    return plant, tree


def store_diagram(period: float = 0.01):
    builder = DiagramBuilder()
    plant, tree = two_link_plant()
    builder.AddSystem(plant)
    store = StampedTransformStore.AddToBuilder(
        builder, plant=plant, tree=tree, period=period, cache_duration=1.0, static=("tool",)
    )
    diagram = builder.Build()
    simulator = Simulator(diagram)
    plant.SetPositionsAndVelocities(
        plant.GetMyMutableContextFromRoot(simulator.get_mutable_context()), [0.3, 0.5, 2.0, -1.5]
    )
    simulator.Initialize()
    return simulator, plant, store


def transforms(simulator, store) -> TransformBuffer:
    return store.transforms_output_port().Eval(store.GetMyContextFromRoot(simulator.get_context()))


@pytest.mark.timeout(60)
def test_store_records_the_plants_pose_at_an_earlier_stamp():
    simulator, plant, store = store_diagram()
    buf_at_start = transforms(simulator, store)
    simulator.AdvanceTo(0.05)
    t0 = simulator.get_context().get_time()
    plant_context = plant.GetMyContextFromRoot(simulator.get_context())
    truth = {
        (target, source): plant.CalcRelativeTransform(
            plant_context, plant.GetFrameByName(target), plant.GetFrameByName(source)
        )
        for target, source in [("world", "link2"), ("link1", "tool"), ("tool", "link1")]
    }
    initial = buf_at_start.lookup("world", "link2", 0.0)
    assert not truth[("world", "link2")].IsNearlyEqualTo(initial, 1e-3)  # the robot has moved
    simulator.AdvanceTo(0.3)
    buf = transforms(simulator, store)
    assert buf.time_range("world", "link1")[0] == 0.0  # the initialization sample
    assert buf.latest_common_time("world", "link2") > t0 + 0.2
    for (target, source), X in truth.items():
        assert_same_pose(buf.lookup(target, source, t0), X, tol=1e-12)
    assert buf.is_static("link2", "tool")
    assert buf.frames() == ["link1", "link2", "tool", "world"]


@pytest.mark.timeout(60)
def test_every_recorded_sample_matches_the_logged_plant_state_at_its_stamp():
    builder = DiagramBuilder()
    plant, tree = two_link_plant()
    builder.AddSystem(plant)
    store = StampedTransformStore.AddToBuilder(builder, plant=plant, tree=tree)
    logger = LogVectorOutput(plant.get_state_output_port(), builder)  # every plant step
    diagram = builder.Build()
    simulator = Simulator(diagram)
    plant.SetPositionsAndVelocities(
        plant.GetMyMutableContextFromRoot(simulator.get_mutable_context()), [0.1, -0.4, 3.0, 2.0]
    )
    simulator.AdvanceTo(0.5)
    buf = transforms(simulator, store)
    log = logger.FindLog(simulator.get_context())
    truth_context = plant.CreateDefaultContext()
    stamps = buf.stamps("link1", "link2")
    assert len(stamps) == 50  # 0.00 ... 0.49; the 0.50 event is still pending
    for stamp in stamps:
        (k,) = np.flatnonzero(np.abs(log.sample_times() - stamp) < 1e-9)[-1:]
        plant.SetPositionsAndVelocities(truth_context, log.data()[:, k])
        X_WT = plant.CalcRelativeTransform(
            truth_context, plant.world_frame(), plant.GetFrameByName("tool")
        )
        assert_same_pose(buf.lookup("world", "tool", stamp), X_WT, tol=1e-12)


@pytest.mark.timeout(60)
def test_the_initial_instant_is_recorded_once_by_initialization():
    simulator, _, store = store_diagram()  # Simulator.Initialize() has run
    assert list(transforms(simulator, store).stamps("link1", "link2")) == [0.0]
    context = store.GetMyMutableContextFromRoot(simulator.get_mutable_context())
    status = store._record(context, context.get_mutable_state())  # the t=0 periodic update
    assert status.severity() == EventStatus.Severity.kDidNothing
    simulator.AdvanceTo(0.025)
    stamps = transforms(simulator, store).stamps("link1", "link2")
    np.testing.assert_allclose(stamps, [0.0, 0.01, 0.02], rtol=0, atol=1e-15)


@pytest.mark.timeout(60)
def test_a_store_of_static_edges_records_them_at_initialization():
    builder = DiagramBuilder()
    plant, tree = two_link_plant()
    builder.AddSystem(plant)
    store = StampedTransformStore.AddToBuilder(builder, plant=plant, tree=tree, static=tree)
    simulator = Simulator(builder.Build())
    simulator.AdvanceTo(0.05)
    buf = transforms(simulator, store)
    assert all(buf.is_static(parent, child) for parent, child in buf.edges())
    assert buf.latest_common_time("world", "tool") is None
    X_WT = plant.CalcRelativeTransform(plant.CreateDefaultContext(), plant.world_frame(),
                                       plant.GetFrameByName("tool"))  # the initial pose
    assert_same_pose(buf.lookup("world", "tool", 123.0), X_WT)


@pytest.mark.timeout(60)
def test_store_keeps_only_cache_duration_and_refuses_older_stamps():
    simulator, _, store = store_diagram()
    simulator.AdvanceTo(2.5)
    buf = transforms(simulator, store)
    lo, hi = buf.time_range("world", "link1")
    assert hi - lo == pytest.approx(1.0, abs=1e-9)
    assert len(buf.stamps("world", "link1")) == 101
    with pytest.raises(ExtrapolationError, match="'tool' into 'world'"):
        buf.lookup("world", "tool", 0.5)


@pytest.mark.timeout(60)
def test_a_handed_out_buffer_is_not_changed_by_later_updates():
    simulator, _, store = store_diagram()
    simulator.AdvanceTo(0.1)
    early = transforms(simulator, store)
    early_range = early.time_range("link1", "link2")
    simulator.AdvanceTo(0.2)
    late = transforms(simulator, store)
    assert late is not early
    assert early.time_range("link1", "link2") == early_range
    assert late.time_range("link1", "link2")[1] > early_range[1]


@pytest.mark.timeout(60)
def test_a_cloned_context_carries_its_own_copy_of_the_buffer():
    simulator, _, store = store_diagram()
    simulator.AdvanceTo(0.1)
    clone = simulator.get_context().Clone()
    simulator.AdvanceTo(0.2)
    cloned = store.transforms_output_port().Eval(store.GetMyContextFromRoot(clone))
    assert cloned is not transforms(simulator, store)
    assert cloned.time_range("link1", "link2")[1] == pytest.approx(0.09)
    assert store.get_name() == "transforms"


@pytest.mark.timeout(60)
def test_store_rejects_unknown_plant_frames_and_broken_trees():
    plant, tree = two_link_plant()
    with pytest.raises(ValueError, match=r"no frame named 'hand'.*known frames: .*link1"):
        StampedTransformStore(plant=plant, tree={**tree, "hand": ("link2", "hand")})
    with pytest.raises(ValueError, match="parent 'pelvis'"):
        StampedTransformStore(plant=plant, tree={"link1": ("pelvis", "link1")})
    with pytest.raises(ValueError, match="loop"):
        StampedTransformStore(
            plant=plant, tree={"link1": ("link2", "link1"), "link2": ("link1", "link2")}
        )
    with pytest.raises(ValueError, match="static"):
        StampedTransformStore(plant=plant, tree=tree, static=("head",))


@pytest.mark.timeout(60)
def test_store_ports_have_the_design_names():
    plant, tree = two_link_plant()
    store = StampedTransformStore(plant=plant, tree=tree)
    assert store.robot_state_input_port().get_name() == "robot_state"
    assert store.robot_state_input_port().size() == plant.num_multibody_states()
    assert store.transforms_output_port().get_name() == "transforms"
