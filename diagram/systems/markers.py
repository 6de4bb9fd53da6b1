"""Meshcat markers: the picked point, the goal, the hand's trail, and the approach: the normal
as an arrow at the pick, the pre-grasp pose as a ghost palm and the palm's frame; for a grasp,
the fitted shape's outline and the grasp frame."""

from __future__ import annotations

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import Box, Cylinder, Meshcat, MeshcatCone, Rgba, Sphere
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import EventStatus, LeafSystem

from diagram.reach.maths import rotation_between
from diagram.systems.scratch import declare_scratch_plant_context, scratch_context
from diagram.systems.transform_buffer import TransformBuffer
from diagram.types import ApproachTarget, Header, PointStamped, ReachStatus
from models.geometry import HAND_SIZE

TRAIL_POINTS = 400

# Okabe & Ito's colour-blind safe palette.
ORANGE = (0.902, 0.624, 0.0)            # #E69F00 the picked point
SKY_BLUE = (0.337, 0.706, 0.914)        # #56B4E9 the hand's trail
BLUISH_GREEN = (0.0, 0.620, 0.451)      # #009E73 the goal; triads' y
BLUE = (0.0, 0.447, 0.698)              # #0072B2 triads' z (the palm's normal)
VERMILLION = (0.835, 0.369, 0.0)        # #D55E00 triads' x
REDDISH_PURPLE = (0.800, 0.475, 0.655)  # #CC79A7 the approach: the normal arrow, the ghost
AXIS_COLORS = {"x": VERMILLION, "y": BLUISH_GREEN, "z": BLUE}

ARROW_RADIUS = 0.003                    # m, the normal arrow's shaft
ARROW_HEAD = (0.02, 0.009)              # m, the arrow head's length and radius
TRIAD_LENGTH = 0.06                     # m, each axis of the palm and pre-grasp triads
TRIAD_RADIUS = 0.0025
GHOST_ALPHA = 0.3                       # the pre-grasp ghost palm's opacity
GHOST_TRIAD_ALPHA = 0.6
OUTLINE_POINTS = 64                     # per circle of a fitted shape's outline
YELLOW = (0.941, 0.894, 0.259)          # #F0E442 the fitted shape
OUTLINE_OFFSET = 0.004                  # m the outline stands off the fitted surface
REPELLED_ALPHA = 0.6                    # an arm body the repulsion pushes: orange, this opaque
REPELLED_SCALE = 1.08                   # ... drawn this much larger than the body

# In r_palm (+z out of the palm face, +x along the hand towards the wrist): the hand box, behind
# the palm face. HAND_SIZE is (thickness, width, length) in the hand link.
PALM_BOX = Box(HAND_SIZE[2], HAND_SIZE[1], HAND_SIZE[0])
X_PALM_BOX = RigidTransform([0.0, 0.0, -HAND_SIZE[0] / 2])


def align_axis(z_from: np.ndarray, z_to: np.ndarray) -> RotationMatrix:
    """The smallest rotation taking unit ``z_from`` onto unit ``z_to`` (the integrator's
    pre-grasp orientation: the palm's +z turned onto -normal, roll left free): the reach's
    own smallest rotation (diagram.reach.maths)."""
    return rotation_between(z_from, z_to)


def _rgba(color: tuple, alpha: float = 1.0) -> Rgba:
    return Rgba(*color, alpha)


SENT_DECIMALS = 6     # a transform or line within 1e-6 (m, rotation entries) of what Meshcat
                      # was last sent is not sent again


class _Commands:
    """Meshcat commands collected for one draw, each under a key (kind, path) with a value to
    compare: ``send`` issues those whose value differs from what a _Mirror says Meshcat holds
    (all when told to) and records the values sent there."""

    def __init__(self) -> None:
        self._items: dict[tuple, tuple] = {}

    def line(self, path: str, points: np.ndarray, width: float, rgba: Rgba) -> None:
        points = np.asarray(points, float)
        value = (np.round(points, SENT_DECIMALS).tobytes(), points.shape, width,
                 (rgba.r(), rgba.g(), rgba.b(), rgba.a()))
        self._items[("line", path)] = (value, lambda m: m.SetLine(path, points, width, rgba))

    def transform(self, path: str, X) -> None:
        M = X.GetAsMatrix4() if isinstance(X, RigidTransform) else np.asarray(X, float)
        self._items[("transform", path)] = (
            np.round(M, SENT_DECIMALS).tobytes(), lambda m: m.SetTransform(path, M))

    def visible(self, path: str, visible: bool) -> None:
        visible = bool(visible)
        self._items[("visible", path)] = (
            visible, lambda m: m.SetProperty(path, "visible", visible))

    def send(self, meshcat: Meshcat, mirror: _Mirror, everything: bool = False) -> int:
        """Issues the commands whose value ``mirror`` does not hold (every one if
        ``everything``); returns how many were sent."""
        count = 0
        for key, (value, issue) in self._items.items():
            if everything or mirror.held.get(key, _UNSENT) != value:
                issue(meshcat)
                mirror.held[key] = value
                count += 1
        mirror.last_sent = count
        return count


_UNSENT = object()


class _Mirror:
    """What the markers have put in Meshcat: {(kind, path): value} as _Commands compares them,
    and how many commands the last draw sent. It mirrors Meshcat's scene (a state outside the
    diagram, changed only by the publish events that send to it), so it lives beside the
    Meshcat handle rather than in a Context: a cloned Context's publish compares with what
    Meshcat really holds. Dropping it costs one full resend, nothing else."""

    def __init__(self) -> None:
        self.held: dict = {}
        self.last_sent = 0


class MeshcatMarkers(LeafSystem):
    """Draws the picked point (orange), the reach goal (green), the hand's trail (sky blue) and,
    while there is a goal, the approach: an arrow from the picked point along the approach
    normal as long as the standoff (reddish purple), the pre-grasp pose as a ghost palm with
    its triad (+z along -normal), and a triad on ``r_palm`` that follows the hand.

    .. pydrake_system::

        name: MeshcatMarkers
        input_ports:
        - robot_state
        - picked_point (optional)
        - transforms (optional)
        - reach_status (optional)
        - approach_target (optional)

    With ``scene_graph`` given, ``repelled/<body>`` draws each arm body (ARM_BODIES) in
    translucent orange, slightly larger than itself, while the repulsion acts on it
    (``reach_status.repelled``).

    For a grasp target (``approach_target.fit``), ``fit/outline`` draws the fitted torus (its
    centre line and the tube's inner and outer edges) or sphere (three great circles) in
    yellow, and ``fit/grasp`` the grasp frame (palm +z along -normal, x along palm_x).

    ``planned_path`` is the palm's way along a path planned round a local minimum
    (``reach_status.path["palm_pelvis"]``), in reddish purple, while that goal lasts.

    Meshcat paths (under ``prefix``): ``picked_point``, ``goal``, ``hand_trail``,
    ``approach/normal`` (origin at the picked point, +z along the normal; children ``shaft``
    and ``head``), ``approach/pregrasp`` (the pre-grasp pose; children ``palm``, ``x``, ``y``,
    ``z``), ``palm_frame`` (r_palm's pose; children ``x``, ``y``, ``z``). Triad axes are
    vermillion, bluish green and blue (Okabe-Ito) for x, y and z.

    The trail is the last TRAIL_POINTS hand positions, sampled every publish period into the
    Context's abstract state by a periodic unrestricted update, which also notes when the
    approach target's seq changed (its fit is drawn in the few draws after that only). A
    periodic publish event at the same times draws: it computes every marker's command from
    the Context (the trail as the update at that time makes it: at one time Drake publishes
    first) and sends only those whose value differs from what Meshcat holds (a _Mirror of the
    markers' part of Meshcat's scene: without that an idle arm cost the browser some 250
    unchanged messages a second); ForcedPublish sends every command.
    """

    def __init__(self, *, meshcat: Meshcat, plant, publish_period: float,
                 prefix: str = "/pickreach", scene_graph=None) -> None:
        super().__init__()
        from diagram.reach.collision_terms import ARM_BODIES

        # Each arm body's collision shapes and their poses in the body (constant).
        self._arm_shapes = {}
        if scene_graph is not None:
            inspector = scene_graph.model_inspector()
            for name in ARM_BODIES:
                body = plant.GetBodyByName(name)
                self._arm_shapes[name] = (body, [
                    (inspector.GetShape(g), inspector.GetPoseInFrame(g))
                    for g in plant.GetCollisionGeometriesForBody(body)])
        self._meshcat = meshcat
        self._plant = plant
        self._prefix = prefix
        self._hand = plant.GetFrameByName("r_hand")
        self._palm = plant.GetFrameByName("r_palm")
        self._scratch = declare_scratch_plant_context(self, plant)
        self._state_port = self.DeclareVectorInputPort("robot_state",
                                                       plant.num_multibody_states())
        self._picked_port = self.DeclareAbstractInputPort(
            "picked_point", AbstractValue.Make(PointStamped(Header(-1.0, ""), np.zeros(3), 0)))
        self._transforms_port = self.DeclareAbstractInputPort(
            "transforms", AbstractValue.Make(TransformBuffer()))
        self._status_port = self.DeclareAbstractInputPort("reach_status",
                                                          AbstractValue.Make(ReachStatus()))
        self._target_port = self.DeclareAbstractInputPort(
            "approach_target", AbstractValue.Make(ApproachTarget(
                Header(-1.0, ""), np.zeros(3), np.array([0.0, 0.0, 1.0]))))
        self._trail = self.DeclareAbstractState(AbstractValue.Make(np.zeros((0, 3))))
        # (seq, simulated time) of the newest approach target seen: its fit is sent to Meshcat
        # in the few publishes after it changes, not at every one.
        self._fit_seen = self.DeclareAbstractState(AbstractValue.Make((0, -1.0)))
        self._mirror = _Mirror()
        self._period = publish_period
        # At t = 0 only the initialization creates the objects; sampling and drawing start one
        # period later.
        self.DeclareInitializationPublishEvent(self._create)
        self.DeclarePeriodicUnrestrictedUpdateEvent(publish_period, publish_period, self._sample)
        self.DeclarePeriodicPublishEvent(publish_period, publish_period, self._publish)
        self.DeclareForcedPublishEvent(self._draw)  # ForcedPublish draws now, as Drake's
        # MeshcatVisualizer does

    def robot_state_input_port(self):
        return self._state_port

    def picked_point_input_port(self):
        return self._picked_port

    def transforms_input_port(self):
        return self._transforms_port

    def reach_status_input_port(self):
        return self._status_port

    def approach_target_input_port(self):
        return self._target_port

    def path(self, name: str) -> str:
        """The Meshcat path of marker ``name`` (e.g. "approach/normal", "palm_frame")."""
        return f"{self._prefix}/{name}"

    def _plant_context(self, context):
        pc = scratch_context(self._scratch, context)
        x = self._state_port.Eval(context)
        # Set only when it differs: setting invalidates the scratch's kinematics, which one
        # draw reads three times (the hand, the palm, the repelled bodies).
        if not np.array_equal(self._plant.GetPositionsAndVelocities(pc), x):
            self._plant.SetPositionsAndVelocities(pc, x)
        return pc

    def last_sent(self, context=None) -> int:
        """How many Meshcat commands the last draw sent (a periodic one skips those Meshcat
        already holds). What Meshcat holds is not the Context's: ``context`` is not needed."""
        return self._mirror.last_sent

    def _seen(self, context) -> tuple[int, float]:
        """(seq, time) of the newest approach target, as the update at this time records it."""
        seen = context.get_abstract_state(self._fit_seen).get_value()
        if self._target_port.HasValue(context):
            seq = self._target_port.Eval(context).seq
            if seq != seen[0]:
                return seq, context.get_time()
        return seen

    def _trail_now(self, context) -> np.ndarray:
        """The trail with the hand's position now, as the update at this time records it."""
        trail = context.get_abstract_state(self._trail).get_value()
        p = self._hand.CalcPoseInWorld(self._plant_context(context)).translation()
        if len(trail) and np.linalg.norm(trail[-1] - p) < 1e-3:
            return trail
        return np.vstack([trail[-(TRAIL_POINTS - 1):], p[None, :]])

    def _sample(self, context, state):
        """Samples the trail and notes a new approach target (drawing is the publish's)."""
        seen = self._seen(context)
        if seen != context.get_abstract_state(self._fit_seen).get_value():
            state.get_mutable_abstract_state(self._fit_seen).set_value(seen)
        trail = self._trail_now(context)
        if trail is not context.get_abstract_state(self._trail).get_value():
            state.get_mutable_abstract_state(self._trail).set_value(trail)
        return EventStatus.Succeeded()

    def _publish(self, context) -> EventStatus:
        """Periodic: sends Meshcat the commands whose value it does not hold yet."""
        out = _Commands()
        self._commands(context, out, self._trail_now(context), self._seen(context)[1])
        out.send(self._meshcat, self._mirror)
        return EventStatus.Succeeded()

    def _draw(self, context) -> None:
        """ForcedPublish: every command sent, whatever Meshcat holds."""
        out = _Commands()
        self._commands(context, out, self._trail_now(context), self._seen(context)[1])
        out.send(self._meshcat, self._mirror, everything=True)

    def _create(self, context) -> None:
        m, path = self._meshcat, self.path
        m.Delete(self._prefix)
        self._mirror = _Mirror()
        m.SetObject(path("picked_point"), Sphere(0.012), _rgba(ORANGE, 0.9))
        m.SetObject(path("goal"), Sphere(0.016), _rgba(BLUISH_GREEN, 0.5))
        # The arrow: a unit-length shaft scaled to the standoff each draw, and a head whose
        # apex sits at the arrow's tip (MeshcatCone's apex is its origin, opening along +z).
        m.SetObject(path("approach/normal/shaft"), Cylinder(ARROW_RADIUS, 1.0),
                    _rgba(REDDISH_PURPLE))
        m.SetObject(path("approach/normal/head"),
                    MeshcatCone(ARROW_HEAD[0], ARROW_HEAD[1], ARROW_HEAD[1]),
                    _rgba(REDDISH_PURPLE))
        m.SetObject(path("approach/pregrasp/palm"), PALM_BOX, _rgba(REDDISH_PURPLE, GHOST_ALPHA))
        m.SetTransform(path("approach/pregrasp/palm"), X_PALM_BOX)
        self._create_triad(path("approach/pregrasp"), GHOST_TRIAD_ALPHA)
        self._create_triad(path("palm_frame"), 1.0)
        self._create_triad(path("fit/grasp"), 1.0)
        for name, (_, shapes) in self._arm_shapes.items():
            for i, (shape, _) in enumerate(shapes):
                m.SetObject(path(f"repelled/{name}/{i}"), shape, _rgba(ORANGE, REPELLED_ALPHA))
            m.SetProperty(path(f"repelled/{name}"), "visible", False)
        for name in ("picked_point", "goal", "approach", "palm_frame", "fit"):
            m.SetProperty(path(name), "visible", False)

    def _create_triad(self, path: str, alpha: float) -> None:
        # Drake's Cylinder runs along its frame's z: turn it onto each axis, half out.
        turn = {"x": RotationMatrix.MakeYRotation(np.pi / 2),
                "y": RotationMatrix.MakeXRotation(-np.pi / 2), "z": RotationMatrix()}
        for axis, R in turn.items():
            m = self._meshcat
            m.SetObject(f"{path}/{axis}", Cylinder(TRIAD_RADIUS, TRIAD_LENGTH),
                        _rgba(AXIS_COLORS[axis], alpha))
            m.SetTransform(f"{path}/{axis}",
                           RigidTransform(R, R.multiply([0.0, 0.0, TRIAD_LENGTH / 2])))

    def _commands(self, context, out: _Commands, trail: np.ndarray, seen: float) -> None:
        """Every marker's Meshcat command for the Context's inputs, the trail and the fit's
        time given (the values the update at this time stores)."""
        path = self.path
        if len(trail) >= 2:
            out.line(path("hand_trail"), trail.T, 2.0, _rgba(SKY_BLUE))
        buffer = (self._transforms_port.Eval(context)
                  if self._transforms_port.HasValue(context) else None)
        if buffer is not None and self._picked_port.HasValue(context):
            picked = self._picked_port.Eval(context)
            if picked.seq > 0:
                self._place(out, path("picked_point"), buffer, picked)
        fresh = seen < 0 or context.get_time() - seen <= 2 * self._period + 1e-9
        if buffer is not None and self._target_port.HasValue(context) and fresh:
            self._draw_fit(out, self._target_port.Eval(context), buffer)
        status = (self._status_port.Eval(context)
                  if self._status_port.HasValue(context) else None)
        if self._arm_shapes:
            self._draw_repelled(out, context, status)
        X_WP = None
        if buffer is not None and status is not None and status.goal_pelvis is not None:
            # The goal lives in pelvis; place it with the newest pelvis pose tf holds.
            try:
                X_WP = buffer.lookup("world", "pelvis")
            except LookupError:
                pass
        palm_path = status.path.get("palm_pelvis") if (status is not None and status.path) else None
        if X_WP is not None and palm_path and len(palm_path) >= 2:
            # The way planned round a local minimum: where the palm goes along it.
            out.line(path("planned_path"), X_WP.multiply(np.asarray(palm_path, float).T), 3.0,
                     _rgba(REDDISH_PURPLE))
            out.visible(path("planned_path"), True)
        else:
            out.visible(path("planned_path"), False)
        if X_WP is None:  # no goal (or no pose for it): no goal, approach or palm frame
            for name in ("goal", "approach", "palm_frame"):
                out.visible(path(name), False)
            return
        out.transform(path("goal"), RigidTransform(X_WP.multiply(np.array(status.goal_pelvis))))
        out.visible(path("goal"), True)
        X_W_palm = self._palm.CalcPoseInWorld(self._plant_context(context))
        out.transform(path("palm_frame"), X_W_palm)
        out.visible(path("palm_frame"), True)
        self._draw_approach(out, status, X_WP, X_W_palm)

    def _draw_approach(self, out: _Commands, status: ReachStatus, X_WP: RigidTransform,
                       X_W_palm: RigidTransform) -> None:
        path = self.path
        if status.normal_pelvis is None or status.pregrasp_pelvis is None:  # approach "none"
            out.visible(path("approach"), False)
            return
        p_goal = X_WP.multiply(np.array(status.goal_pelvis))
        p_pre = X_WP.multiply(np.array(status.pregrasp_pelvis))
        n = X_WP.rotation().multiply(np.array(status.normal_pelvis))
        n /= np.linalg.norm(n)
        length = float(np.linalg.norm(p_pre - p_goal))
        out.visible(path("approach"), True)
        # The arrow: origin at the pick, +z along the normal, tip at the standoff.
        out.transform(path("approach/normal"),
                      RigidTransform(RotationMatrix.MakeFromOneVector(n, 2), p_goal))
        head = min(ARROW_HEAD[0], length / 2)
        shaft = np.diag([1.0, 1.0, max(length - head, 1e-6), 1.0])
        shaft[2, 3] = (length - head) / 2
        out.transform(path("approach/normal/shaft"), shaft)
        tip = RigidTransform(RotationMatrix.MakeXRotation(np.pi), [0.0, 0.0, length]).GetAsMatrix4()
        tip[:3, :3] *= head / ARROW_HEAD[0]   # a standoff shorter than two heads: a smaller one
        out.transform(path("approach/normal/head"), tip)
        out.visible(path("approach/normal"), length > 1e-6)
        # The ghost: the palm's pose turned the shortest way onto -normal, at the pre-grasp
        # point; as the integrator drives it (roll about the normal left free).
        R_W_palm = X_W_palm.rotation()
        R = align_axis(R_W_palm.col(2), -n).multiply(R_W_palm)
        out.transform(path("approach/pregrasp"), RigidTransform(R, p_pre))

    def _draw_repelled(self, out: _Commands, context, status: ReachStatus | None) -> None:
        """Orange over each arm body the repulsion pushed at the last step."""
        path = self.path
        pushed = {r.split("/")[0] for r in (status.repelled if status is not None else ())}
        pc = self._plant_context(context)
        scale = np.diag([REPELLED_SCALE] * 3 + [1.0])
        for name, (body, shapes) in self._arm_shapes.items():
            visible = name in pushed
            out.visible(path(f"repelled/{name}"), visible)
            if not visible:
                continue
            X_WB = body.EvalPoseInWorld(pc)
            for i, (_, X_BG) in enumerate(shapes):
                out.transform(path(f"repelled/{name}/{i}"),
                              X_WB.multiply(X_BG).GetAsMatrix4() @ scale)

    def _draw_fit(self, out: _Commands, target: ApproachTarget, buffer: TransformBuffer) -> None:
        """The grasp target's fitted shape and grasp frame, placed through tf at its stamp."""
        path = self.path
        fit = target.fit
        if not fit or not fit.get("accepted") or target.seq <= 0:
            out.visible(path("fit"), False)
            return
        try:
            X_WC = buffer.lookup("world", target.header.frame_id, target.header.stamp)
        except LookupError:
            return
        c = np.array(fit["center"])
        circles = []
        angles = np.linspace(0.0, 2 * np.pi, OUTLINE_POINTS + 1)
        if fit["shape"] == "torus":
            a = np.array(fit["axis"])
            e1 = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
            e1 /= np.linalg.norm(e1)
            e2 = np.cross(a, e1)
            # The tube's inner and outer edges and its crest towards the driver, each a few
            # millimetres proud of the surface so that the rim does not hide them.
            proud = fit["tube_radius"] + OUTLINE_OFFSET
            for radius, lift in ((fit["radius"] - proud, 0.0), (fit["radius"], proud),
                                 (fit["radius"] + proud, 0.0)):
                circles.append(c + lift * a + radius * (np.outer(np.cos(angles), e1)
                                                        + np.outer(np.sin(angles), e2)))
        else:
            r = fit["radius"] + OUTLINE_OFFSET
            for i, j in ((0, 1), (1, 2), (0, 2)):
                ring = np.zeros((len(angles), 3))
                ring[:, i], ring[:, j] = r * np.cos(angles), r * np.sin(angles)
                circles.append(c + ring)
        for k, ring in enumerate(circles):
            out.line(path(f"fit/outline/{k}"), X_WC.multiply(ring.T), 3.0, _rgba(YELLOW))
        z = -target.normal
        x = target.palm_x if target.palm_x is not None else np.cross(
            z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
        x = x / np.linalg.norm(x)
        R = RotationMatrix(np.column_stack([x, np.cross(z, x), z]))
        out.transform(path("fit/grasp"), X_WC.multiply(RigidTransform(R, target.point)))
        out.visible(path("fit"), True)

    def _place(self, out: _Commands, path: str, buffer: TransformBuffer,
               point: PointStamped) -> None:
        """Puts a marker at ``point`` (any frame, its own stamp) in the world, if tf can."""
        try:
            p_W = buffer.transform_point(point, "world").point
        except LookupError:
            return
        out.transform(path, RigidTransform(p_W))
        out.visible(path, True)
