"""MeshcatMarkers in a real diagram: the normal arrow at the pick, the pre-grasp ghost and the
palm frame, read back through Meshcat's own scene tree."""

from __future__ import annotations

import dataclasses
import struct

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from diagram.build import build_diagram, start_meshcat
from diagram.config import Config, MeshcatConfig
from diagram.systems.markers import ARROW_HEAD, REDDISH_PURPLE, align_axis
from diagram.types import ApproachTarget, Header

pytestmark = pytest.mark.timeout(300)

GOAL = np.array([0.45, -0.29, 0.25])      # pelvis frame, in front of the hand's start
NORMAL = np.array([-1.0, 0.0, 0.0])       # the surface faces the robot


# ---- Meshcat's packed (msgpack) messages ---------------------------------------------------

def unpack(data: bytes):
    """The value of one msgpack message (the subset Meshcat's messages use, and more)."""
    value, end = _unpack(data, 0)
    assert end == len(data)
    return value


def _unpack(b: bytes, i: int):  # noqa: C901 - one case per msgpack type
    t = b[i]
    i += 1
    if t <= 0x7F:
        return t, i
    if t >= 0xE0:
        return t - 0x100, i
    if 0x80 <= t <= 0x8F:
        return _map(b, i, t & 0x0F)
    if 0x90 <= t <= 0x9F:
        return _array(b, i, t & 0x0F)
    if 0xA0 <= t <= 0xBF:
        n = t & 0x1F
        return b[i:i + n].decode(), i + n
    fixed = {0xC0: None, 0xC2: False, 0xC3: True}
    if t in fixed:
        return fixed[t], i
    numbers = {0xCA: ">f", 0xCB: ">d", 0xCC: ">B", 0xCD: ">H", 0xCE: ">I", 0xCF: ">Q",
               0xD0: ">b", 0xD1: ">h", 0xD2: ">i", 0xD3: ">q"}
    if t in numbers:
        size = struct.calcsize(numbers[t])
        return struct.unpack(numbers[t], b[i:i + size])[0], i + size
    sizes = {0xC4: 1, 0xC5: 2, 0xC6: 4, 0xD9: 1, 0xDA: 2, 0xDB: 4, 0xDC: 2, 0xDD: 4, 0xDE: 2,
             0xDF: 4, 0xC7: 1, 0xC8: 2, 0xC9: 4}
    if t in sizes:
        k = sizes[t]
        n = int.from_bytes(b[i:i + k], "big")
        i += k
        if t in (0xDC, 0xDD):
            return _array(b, i, n)
        if t in (0xDE, 0xDF):
            return _map(b, i, n)
        if t in (0xC7, 0xC8, 0xC9):  # ext: (type, bytes)
            return (b[i], b[i + 1:i + 1 + n]), i + 1 + n
        raw = b[i:i + n]
        return (raw.decode() if t in (0xD9, 0xDA, 0xDB) else raw), i + n
    if 0xD4 <= t <= 0xD8:  # fixext 1, 2, 4, 8, 16
        n = 1 << (t - 0xD4)
        return (b[i], b[i + 1:i + 1 + n]), i + 1 + n
    raise ValueError(f"msgpack type 0x{t:02x} at {i - 1}")


def _array(b: bytes, i: int, n: int):
    out = []
    for _ in range(n):
        v, i = _unpack(b, i)
        out.append(v)
    return out, i


def _map(b: bytes, i: int, n: int):
    out = {}
    for _ in range(n):
        k, i = _unpack(b, i)
        out[k], i = _unpack(b, i)
    return out, i


def local_matrix(meshcat, path: str) -> np.ndarray:
    """The 4x4 transform Meshcat holds for ``path`` relative to its parent (identity if none)."""
    packed = meshcat._GetPackedTransform(path)
    if not packed:
        return np.eye(4)
    message = unpack(packed)
    assert message["type"] == "set_transform" and message["path"] == path
    return np.array(message["matrix"], float).reshape(4, 4).T  # three.js: column-major


def world_matrix(meshcat, path: str) -> np.ndarray:
    """The pose of ``path`` in the world: the product of the transforms along the path."""
    parts = path.strip("/").split("/")
    X = np.eye(4)
    for k in range(1, len(parts) + 1):
        X = X @ local_matrix(meshcat, "/" + "/".join(parts[:k]))
    return X


def visible(meshcat, path: str) -> bool:
    packed = meshcat._GetPackedProperty(path, "visible")
    return True if not packed else bool(unpack(packed)["value"])


def shown(meshcat, path: str) -> bool:
    """Whether ``path`` and every path above it are visible."""
    parts = path.strip("/").split("/")
    return all(visible(meshcat, "/" + "/".join(parts[:k])) for k in range(1, len(parts) + 1))


def material(meshcat, path: str) -> dict:
    """The three.js material of the object drawn at ``path``."""
    message = unpack(meshcat._GetPackedObject(path))
    assert message["type"] == "set_object"
    return message["object"]["materials"][0]


def hex_color(rgb) -> int:
    r, g, b = (int(round(c * 255)) for c in rgb)
    return (r << 16) | (g << 8) | b


def same_color(packed: int, rgb) -> bool:
    """Whether a three.js colour is ``rgb`` to within one level per channel (Meshcat rounds a
    channel down or to the nearest)."""
    channels = ((packed >> 16) & 255, (packed >> 8) & 255, packed & 255)
    return all(abs(c - x * 255) <= 1.0 for c, x in zip(channels, rgb, strict=True))


# ---- the diagram ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def meshcat():
    return start_meshcat(MeshcatConfig(port=0))


def build(meshcat, approach: str = "normal"):
    """The robot, the transform store, the integrator and the markers (no stereo, selector or
    page), in a simulator, initialized, with no goal yet."""
    config = Config(with_stereo=False, with_selector=False).with_overrides(
        reach={"approach": approach})
    built = build_diagram(config, meshcat=meshcat)
    context = built.create_context()
    sim = Simulator(built.diagram, context)
    sim.Initialize()
    return built, context, sim


def give_goal(built, context, p=GOAL, normal=NORMAL) -> None:
    reach = built.systems["reach"]
    reach.goal_input_port().FixValue(
        reach.GetMyContextFromRoot(context),
        ApproachTarget(Header(context.get_time(), "pelvis"), np.asarray(p, float),
                       np.asarray(normal, float), seq=1))


def test_align_axis_is_the_smallest_rotation_onto_the_axis():
    rng = np.random.default_rng(3)
    for _ in range(50):
        a, b = rng.normal(size=3), rng.normal(size=3)
        a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
        R = align_axis(a, b).matrix()
        np.testing.assert_allclose(R @ a, b, atol=1e-12)
        axis = np.cross(a, b)  # the smallest rotation turns about a x b: it keeps it
        np.testing.assert_allclose(R @ axis, axis, atol=1e-12)
    for a in (np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0])):
        np.testing.assert_allclose(align_axis(a, a).matrix(), np.eye(3))
        np.testing.assert_allclose(align_axis(a, -a).matrix() @ a, -a, atol=1e-12)


def test_arrow_ghost_and_palm_frame_are_drawn_where_the_reach_status_says(meshcat):
    built, context, sim = build(meshcat)
    markers = built.systems["markers"]
    path = markers.path
    plant = built.plant
    pc = plant.GetMyContextFromRoot(context)
    for name in ("approach/normal/shaft", "approach/normal/head", "approach/pregrasp/palm",
                 "approach/pregrasp/z", "palm_frame/x", "palm_frame/y", "palm_frame/z", "goal"):
        assert meshcat.HasPath(path(name)), name
    assert material(meshcat, path("approach/normal/shaft"))["color"] == hex_color(REDDISH_PURPLE)

    # No goal: nothing of the approach is shown.
    sim.AdvanceTo(0.3)
    for name in ("goal", "approach/normal", "approach/pregrasp", "palm_frame"):
        assert not shown(meshcat, path(name)), name

    give_goal(built, context)
    palms = []
    for t in (0.6, 1.5):
        sim.AdvanceTo(t)
        markers.ForcedPublish(markers.GetMyContextFromRoot(context))  # draw the plant now
        status = built.systems["reach"].status_output_port().Eval(
            built.systems["reach"].GetMyContextFromRoot(context))
        assert status.goal_pelvis is not None and status.pregrasp_pelvis is not None
        X_WP = plant.GetFrameByName("pelvis").CalcPoseInWorld(pc)
        p_goal = X_WP.multiply(np.array(status.goal_pelvis))
        p_pre = X_WP.multiply(np.array(status.pregrasp_pelvis))
        n_W = X_WP.rotation().multiply(np.array(status.normal_pelvis))
        standoff = np.linalg.norm(p_pre - p_goal)
        assert standoff == pytest.approx(built.config.reach.standoff)
        np.testing.assert_allclose(p_goal, X_WP.multiply(GOAL), atol=1e-9)
        np.testing.assert_allclose(n_W, X_WP.rotation().multiply(NORMAL), atol=1e-9)

        # The arrow starts at the pick and runs along the normal; its head's apex is the tip.
        for name in ("goal", "approach/normal/shaft", "approach/normal/head",
                     "approach/pregrasp/palm", "palm_frame/z"):
            assert shown(meshcat, path(name)), name
        arrow = world_matrix(meshcat, path("approach/normal"))
        np.testing.assert_allclose(arrow[:3, 3], p_goal, atol=1e-9)
        np.testing.assert_allclose(arrow[:3, 2], n_W, atol=1e-9)
        shaft = world_matrix(meshcat, path("approach/normal/shaft"))
        np.testing.assert_allclose((shaft @ [0, 0, -0.5, 1])[:3], p_goal, atol=1e-9)
        np.testing.assert_allclose((shaft @ [0, 0, 0.5, 1])[:3],
                                   p_goal + (standoff - ARROW_HEAD[0]) * n_W, atol=1e-9)
        head = world_matrix(meshcat, path("approach/normal/head"))
        np.testing.assert_allclose(head[:3, 3], p_pre, atol=1e-9)    # the cone's apex
        np.testing.assert_allclose(head[:3, 2], -n_W, atol=1e-9)     # opening back to the pick
        np.testing.assert_allclose(world_matrix(meshcat, path("goal"))[:3, 3], p_goal,
                                   atol=1e-9)

        # The ghost: at the pre-grasp point, its +z (the palm's normal) along -normal, turned
        # from the palm's orientation now the shortest way.
        X_W_palm = plant.GetFrameByName("r_palm").CalcPoseInWorld(pc)
        ghost = world_matrix(meshcat, path("approach/pregrasp"))
        np.testing.assert_allclose(ghost[:3, 3], p_pre, atol=1e-9)
        np.testing.assert_allclose(ghost[:3, 2], -n_W, atol=1e-9)
        z_palm = X_W_palm.rotation().col(2)
        np.testing.assert_allclose(np.cross(z_palm, -n_W) @ ghost[:3, :3],
                                   np.cross(z_palm, -n_W) @ X_W_palm.rotation().matrix(),
                                   atol=1e-9)
        ghost_z_axis = world_matrix(meshcat, path("approach/pregrasp/z"))
        np.testing.assert_allclose(ghost_z_axis[:3, 2], -n_W, atol=1e-9)
        assert material(meshcat, path("approach/pregrasp/palm"))["opacity"] < 0.5

        # The palm frame follows r_palm.
        np.testing.assert_allclose(world_matrix(meshcat, path("palm_frame")),
                                   X_W_palm.GetAsMatrix4(), atol=1e-9)
        for axis, column in (("x", 0), ("y", 1), ("z", 2)):
            X = world_matrix(meshcat, path(f"palm_frame/{axis}"))
            np.testing.assert_allclose(X[:3, 2], X_W_palm.rotation().col(column), atol=1e-9)
        palms.append(X_W_palm.translation())
    # The hand moved between the two looks, and the palm frame with it.
    assert np.linalg.norm(palms[1] - palms[0]) > 0.01


def test_periodic_draws_send_meshcat_only_what_changed(meshcat):
    built, context, sim = build(meshcat)
    markers = built.systems["markers"]
    mc = markers.GetMyContextFromRoot(context)
    path = markers.path
    sim.AdvanceTo(built.config.meshcat.publish_period + 0.01)  # the first periodic draw: all
    first = markers.last_sent(mc)
    assert first >= 10
    # No goal, the arm held still (it settles onto its PD hold in the first 0.4 s, the trail
    # growing): nothing changes, nothing is sent.
    for t in (1.0, 1.5):
        sim.AdvanceTo(t)
        assert markers.last_sent(mc) == 0
    assert not shown(meshcat, path("goal"))
    # A goal: the periodic draws alone (no ForcedPublish) show it where it is, and move the
    # palm frame with the hand.
    give_goal(built, context)
    sim.AdvanceTo(1.81)                     # just after the draw at 1.8
    assert markers.last_sent(mc) > 0
    X_WP = built.plant.GetFrameByName("pelvis").CalcPoseInWorld(
        built.plant.GetMyContextFromRoot(context))
    assert shown(meshcat, path("goal"))
    np.testing.assert_allclose(world_matrix(meshcat, path("goal"))[:3, 3],
                               X_WP.multiply(GOAL), atol=1e-6)
    X_W_palm = built.plant.GetFrameByName("r_palm").CalcPoseInWorld(
        built.plant.GetMyContextFromRoot(context))
    # The palm frame as of the last draw (0.01 s old), within 1 cm.
    np.testing.assert_allclose(world_matrix(meshcat, path("palm_frame"))[:3, 3],
                               X_W_palm.translation(), atol=0.01)


def test_position_only_reach_shows_the_palm_frame_but_no_approach(meshcat):
    built, context, sim = build(meshcat, approach="none")
    path = built.systems["markers"].path
    give_goal(built, context)
    sim.AdvanceTo(0.5)
    assert shown(meshcat, path("goal")) and shown(meshcat, path("palm_frame"))
    assert not shown(meshcat, path("approach"))


def test_meshcat_listens_on_this_machine_only_unless_a_host_is_given():
    import socket

    from diagram.config import MeshcatConfig

    local = start_meshcat(MeshcatConfig(port=0))
    anywhere = start_meshcat(MeshcatConfig(port=0, host="0.0.0.0"))
    assert local.web_url().startswith("http://127.0.0.1:")
    assert anywhere.web_url().startswith("http://0.0.0.0:")
    # This machine's own non-loopback address reaches only the one that was told to listen.
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        probe.connect(("10.255.255.255", 1))         # no packet is sent: picks the route
        own = probe.getsockname()[0]
    finally:
        probe.close()
    if own.startswith("127."):
        pytest.skip(f"this machine has no non-loopback address ({own})")
    for meshcat, reachable in ((local, False), (anywhere, True)):
        with socket.socket() as s:
            s.settimeout(2.0)
            ok = s.connect_ex((own, meshcat.port())) == 0
        assert ok == reachable, (own, meshcat.web_url())


def test_a_path_planned_round_a_local_minimum_is_drawn_where_the_palm_goes(meshcat):
    """Behind the rim at a 5 mm safety distance the damper stalls the reach and a path is
    planned (tests/test_collision.py); Meshcat draws the palm's way along it, in reddish
    purple, from where the palm was to the planned pre-grasp posture's palm."""
    from benchmarks.bench_collision import TARGETS

    config = Config(with_stereo=False, with_selector=False).with_overrides(
        reach={"approach": "normal", "safety_distance": 0.005, "path_clearance": 0.010})
    built = build_diagram(config, meshcat=meshcat)
    context = built.create_context()
    sim = Simulator(built.diagram, context)
    sim.Initialize()
    markers, reach = built.systems["markers"], built.systems["reach"]
    pc = built.plant.GetMyContextFromRoot(context)
    X_PW = built.plant.GetFrameByName("pelvis").CalcPoseInWorld(pc).inverse()
    p_W, n_W = TARGETS["dashboard behind the rim, high (rim)"]
    give_goal(built, context, X_PW @ p_W, X_PW.rotation() @ n_W)
    sim.AdvanceTo(0.3)
    assert not shown(meshcat, markers.path("planned_path"))         # no plan yet
    t, status = context.get_time(), None
    while t < 9.0:
        t += 0.1
        sim.AdvanceTo(t)
        status = reach.status_output_port().Eval(reach.GetMyContextFromRoot(context))
        if status.path:
            break
    assert status.path and status.path["found"], status.reason
    markers.ForcedPublish(markers.GetMyContextFromRoot(context))
    path = markers.path("planned_path")
    assert shown(meshcat, path)
    line = unpack(meshcat._GetPackedObject(path))
    assert line["object"]["object"]["type"] == "Line"
    assert material(meshcat, path)["color"] == hex_color(REDDISH_PURPLE)
    palm = np.asarray(status.path["palm_pelvis"])
    assert len(palm) >= 10
    # The line starts at the palm where the plan began and goes round: the palm travels more
    # than twice the straight distance between its ends (the stall was 25 mm short; the path
    # mostly turns the elbow out of the way, so the palm's own detour is short).
    np.testing.assert_allclose(palm[0], status.hand_pelvis, atol=0.03)
    travel = float(np.sum(np.linalg.norm(np.diff(palm, axis=0), axis=1)))
    straight = float(np.linalg.norm(palm[-1] - palm[0]))
    print(f"palm travel {travel * 1000:.0f} mm, ends {straight * 1000:.0f} mm apart")
    assert travel > 0.04 and travel > 2 * straight


# ---- every drawing path, with the inputs given (no reach, no selector) -----------------------

STAMP = 0.2          # s, the fits' and the picks' stamp: the transform store holds it by 0.3


def build_fixed(meshcat):
    """The robot, the transform store and the markers alone: their picked point, approach
    target and reach status ports are free for a test to give. Advanced to 0.3 s."""
    config = Config(with_stereo=False, with_selector=False, with_reach=False)
    built = build_diagram(config, meshcat=meshcat)
    context = built.create_context()
    sim = Simulator(built.diagram, context)
    sim.Initialize()
    sim.AdvanceTo(0.3)
    markers = built.systems["markers"]
    mc = markers.GetMyContextFromRoot(context)
    X_WP = markers.transforms_input_port().Eval(mc).lookup("world", "pelvis", STAMP)
    np.testing.assert_allclose(X_WP.GetAsMatrix4(), built.plant.GetFrameByName(
        "pelvis").CalcPoseInWorld(built.plant.GetMyContextFromRoot(context)).GetAsMatrix4(),
        atol=1e-9)  # the pelvis sits still: tf at the stamp is where it is now
    return built, context, sim, markers, mc, X_WP


def line_points(meshcat, path: str) -> np.ndarray:
    """The world points (n x 3) of the line Meshcat holds at ``path``."""
    message = unpack(meshcat._GetPackedObject(path))
    assert message["object"]["object"]["type"] == "Line"
    ext_type, raw = message["object"]["geometries"][0]["data"]["attributes"]["position"]["array"]
    assert ext_type == 0x17                                  # Float32Array
    points = np.frombuffer(raw, "<f4").reshape(-1, 3).astype(float)
    X = world_matrix(meshcat, path)
    return points @ X[:3, :3].T + X[:3, 3]


def grasp_target(seq: int, fit: dict, normal, palm_x, point) -> ApproachTarget:
    return ApproachTarget(Header(STAMP, "pelvis"), np.asarray(point, float),
                          np.asarray(normal, float), seq=seq, grasp="wheel",
                          palm_x=np.asarray(palm_x, float), fit=fit)


def test_a_torus_fit_is_outlined_and_its_grasp_frame_drawn_through_tf_at_its_stamp(meshcat):
    from diagram.systems.markers import OUTLINE_OFFSET, OUTLINE_POINTS, YELLOW

    built, context, sim, markers, mc, X_WP = build_fixed(meshcat)
    path = markers.path
    assert not shown(meshcat, path("fit"))
    c, a = np.array([0.5, -0.3, 0.3]), np.array([-0.8, 0.0, 0.6])
    R, r = 0.18, 0.015
    normal, palm_x = np.array([-1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])
    point = c + np.array([0.0, -R, 0.0])
    fit = {"accepted": True, "shape": "torus", "center": c.tolist(), "axis": a.tolist(),
           "radius": R, "tube_radius": r}
    markers.approach_target_input_port().FixValue(mc, grasp_target(1, fit, normal, palm_x, point))
    sim.AdvanceTo(0.36)                  # the periodic publish at 0.35 draws the new fit
    assert shown(meshcat, path("fit/outline/0")) and shown(meshcat, path("fit/grasp"))
    assert same_color(material(meshcat, path("fit/outline/1"))["color"], YELLOW)
    # In pelvis: the tube's inner and outer edges in the centre plane, the crest lifted along
    # the axis, each OUTLINE_OFFSET proud of the tube's surface.
    a_unit = a / np.linalg.norm(a)
    proud = r + OUTLINE_OFFSET
    X_PW = X_WP.inverse()
    for k, (radius, lift) in enumerate(((R - proud, 0.0), (R, proud), (R + proud, 0.0))):
        ring = line_points(meshcat, path(f"fit/outline/{k}")) @ X_PW.rotation().matrix().T \
            + X_PW.translation()
        assert len(ring) == OUTLINE_POINTS + 1
        along = (ring - c) @ a_unit
        across = np.linalg.norm((ring - c) - np.outer(along, a_unit), axis=1)
        np.testing.assert_allclose(along, lift, atol=1e-6)
        np.testing.assert_allclose(across, radius, atol=1e-6)
        np.testing.assert_allclose(ring[0], ring[-1], atol=1e-6)       # closed
    # The grasp frame: at the grasp point, +z along -normal, x along palm_x.
    grasp = world_matrix(meshcat, path("fit/grasp"))
    np.testing.assert_allclose(grasp[:3, 3], X_WP.multiply(point), atol=1e-9)
    np.testing.assert_allclose(grasp[:3, 2], X_WP.rotation().multiply(-normal), atol=1e-9)
    np.testing.assert_allclose(grasp[:3, 0], X_WP.rotation().multiply(palm_x), atol=1e-9)
    # Drawn in the few publishes after the target changed, then left as it is.
    sim.AdvanceTo(0.61)
    assert markers.last_sent(mc) == 0 and shown(meshcat, path("fit/outline/2"))


def test_a_sphere_fit_is_three_great_circles_and_a_refused_fit_is_hidden(meshcat):
    from diagram.systems.markers import OUTLINE_OFFSET

    built, context, sim, markers, mc, X_WP = build_fixed(meshcat)
    path = markers.path
    c, radius = np.array([0.45, -0.35, 0.05]), 0.03
    normal = np.array([-0.6, 0.0, 0.8])
    fit = {"accepted": True, "shape": "sphere", "center": c.tolist(), "radius": radius}
    target = ApproachTarget(Header(STAMP, "pelvis"), c - radius * normal, normal, seq=1,
                            grasp="handle", fit=fit)
    port = markers.approach_target_input_port()
    port.FixValue(mc, target)
    markers.ForcedPublish(mc)
    X_PW = X_WP.inverse()
    for k, flat in enumerate((2, 0, 1)):   # the circles in the xy, yz and xz planes of pelvis
        ring = line_points(meshcat, path(f"fit/outline/{k}")) @ X_PW.rotation().matrix().T \
            + X_PW.translation()
        np.testing.assert_allclose(np.linalg.norm(ring - c, axis=1), radius + OUTLINE_OFFSET,
                                   atol=1e-6)
        np.testing.assert_allclose(ring[:, flat], c[flat], atol=1e-6)
    # No palm_x: the grasp frame's x is some axis across the normal, its z along -normal.
    grasp = world_matrix(meshcat, path("fit/grasp"))
    np.testing.assert_allclose(grasp[:3, 2], X_WP.rotation().multiply(-normal), atol=1e-9)
    assert abs(grasp[:3, 0] @ grasp[:3, 2]) < 1e-9
    assert shown(meshcat, path("fit"))
    # A refused fit (the next pick) hides the outline and the grasp frame.
    port.FixValue(mc, dataclasses.replace(target, seq=2, fit={**fit, "accepted": False}))
    sim.AdvanceTo(0.41)
    assert not shown(meshcat, path("fit"))


def test_the_picked_point_the_trail_and_the_repelled_bodies_are_drawn_where_they_are(meshcat):
    from diagram.reach.collision_terms import ARM_BODIES
    from diagram.systems.markers import REPELLED_SCALE, SKY_BLUE
    from diagram.types import PointStamped, ReachStatus

    built, context, sim, markers, mc, X_WP = build_fixed(meshcat)
    path = markers.path
    plant, pc = built.plant, built.plant.GetMyContextFromRoot(context)
    assert not shown(meshcat, path("picked_point"))
    p = np.array([0.4, -0.2, 0.1])
    markers.picked_point_input_port().FixValue(mc, PointStamped(Header(STAMP, "pelvis"), p, 1))
    markers.reach_status_input_port().FixValue(mc, ReachStatus(repelled=("r_larm/dashboard",)))
    sim.AdvanceTo(0.41)
    assert shown(meshcat, path("picked_point"))
    np.testing.assert_allclose(world_matrix(meshcat, path("picked_point"))[:3, 3],
                               X_WP.multiply(p), atol=1e-9)
    # The trail ends where the hand is at the last draw (0.4 s: the plant has not moved since).
    trail = line_points(meshcat, path("hand_trail"))
    assert len(trail) >= 2
    assert same_color(material(meshcat, path("hand_trail"))["color"], SKY_BLUE)
    hand = plant.GetFrameByName("r_hand").CalcPoseInWorld(pc).translation()
    np.testing.assert_allclose(trail[-1], hand, atol=2e-3)
    # The pushed body in orange over itself, a little larger; the others hidden.
    for name in ARM_BODIES:
        assert shown(meshcat, path(f"repelled/{name}/0")) == (name == "r_larm"), name
    X_WB = plant.GetBodyByName("r_larm").EvalPoseInWorld(pc)
    inspector = built.scene_graph.model_inspector()
    g = plant.GetCollisionGeometriesForBody(plant.GetBodyByName("r_larm"))[0]
    X_BG = inspector.GetPoseInFrame(g)
    drawn = world_matrix(meshcat, path("repelled/r_larm/0"))
    # (drawn at 0.40 s; the arm, settling on its hold, moves well under 0.1 mm by 0.41 s)
    np.testing.assert_allclose(drawn[:3, 3], X_WB.multiply(X_BG).translation(), atol=1e-4)
    np.testing.assert_allclose(drawn[:3, :3], X_WB.multiply(X_BG).rotation().matrix()
                               * REPELLED_SCALE, atol=1e-4)
    # Nothing pushed any more: hidden at the next draw.
    markers.reach_status_input_port().FixValue(mc, ReachStatus())
    sim.AdvanceTo(0.41 + built.config.meshcat.publish_period)
    assert not shown(meshcat, path("repelled/r_larm"))


def test_the_stereo_cloud_is_drawn_once_per_frame_at_its_capture_pose_with_its_stamp(meshcat):
    """CloudVisualizer in the built diagram (real stereo at 320x176): the update records each
    new frame's stamp, the publish at the end of that step draws it, once."""
    from diagram.systems.cloud_visualizer import STAMP_PROPERTY

    config = Config(with_reach=False, with_selector=False).with_overrides(
        stereo={"width": 320, "height": 176})
    built = build_diagram(config, meshcat=meshcat)
    context = built.create_context()
    sim = Simulator(built.diagram, context)
    sim.Initialize()
    stereo, viz = built.systems["stereo"], built.systems["stereo.cloud_visualizer"]
    vc, path = viz.GetMyContextFromRoot(context), config.meshcat.cloud_path
    sim.AdvanceTo(0.05)
    frame = stereo.frame(stereo.GetMyContextFromRoot(context))
    assert viz.drawn_stamp(vc) == frame.cloud.header.stamp == 0.0
    message = unpack(meshcat._GetPackedObject(path))
    _, raw = message["object"]["geometries"][0]["data"]["attributes"]["position"]["array"]
    xyz = frame.cloud.xyz[::viz._stride, ::viz._stride].reshape(-1, 3)
    assert len(raw) // 12 == int(np.isfinite(xyz[:, 2]).sum()) > 100
    np.testing.assert_allclose(world_matrix(meshcat, path), frame.X_WC.GetAsMatrix4(),
                               atol=1e-6)
    assert unpack(meshcat._GetPackedProperty(f"{path}/<object>", STAMP_PROPERTY))[
        "value"] == 0.0
    # Deleted from Meshcat, the same frame is not drawn again; the next frame is.
    meshcat.Delete(path)
    period = 1.0 / config.stereo.rate_hz
    sim.AdvanceTo(period - 0.01)
    assert not meshcat.HasPath(path)
    sim.AdvanceTo(period + 0.01)
    frame = stereo.frame(stereo.GetMyContextFromRoot(context))
    assert viz.drawn_stamp(vc) == frame.cloud.header.stamp == pytest.approx(period)
    assert meshcat.HasPath(path)
    assert unpack(meshcat._GetPackedProperty(f"{path}/<object>", STAMP_PROPERTY))[
        "value"] == pytest.approx(period)
