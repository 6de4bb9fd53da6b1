"""MeshcatMarkers in a real diagram: the normal arrow at the pick, the pre-grasp ghost and the
palm frame, read back through Meshcat's own scene tree."""

from __future__ import annotations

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
    sim.AdvanceTo(0.06)                     # the first periodic draw: everything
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
    sim.AdvanceTo(1.8)
    assert markers.last_sent(mc) > 0
    X_WP = built.plant.GetFrameByName("pelvis").CalcPoseInWorld(
        built.plant.GetMyContextFromRoot(context))
    assert shown(meshcat, path("goal"))
    np.testing.assert_allclose(world_matrix(meshcat, path("goal"))[:3, 3],
                               X_WP.multiply(GOAL), atol=1e-6)
    X_W_palm = built.plant.GetFrameByName("r_palm").CalcPoseInWorld(
        built.plant.GetMyContextFromRoot(context))
    # The palm frame as of the last draw (at most a publish period old), within 1 cm.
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
