"""One task-space control step of the reach: the sequencer's phase rule, the Jacobian-transpose
step towards its target (the palm's pose, or the r_hand point for approach "none"), a planned
path followed instead where there is one, the collision terms, a grasp's centring, and then
the lead clamp, the stall watch and the command (finish).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from diagram.reach import commands, paths, stall
from diagram.reach import sequencer as seq
from diagram.reach.goal import ReachGoal, replace
from diagram.reach.maths import (
    jacobian_transpose_step,
    palm_pose_error,
    scale_to_max_step,
    straight_step,
)
from diagram.systems.arm_postures import remember, way_left

CENTRING_STEP = 0.001       # m per step the palm gives way towards the one touching finger
CENTRING_LIMIT = 0.012      # m, at most this far from where it touched


class TaskStep:
    """The step of ``reach`` (the JacobianTransposeIntegrator owning it)."""

    def __init__(self, reach) -> None:
        self._r = reach
        self._cfg = reach.config
        self._arm = reach.arm

    def measure(self, context, g: ReachGoal, q_full, force: float, X=None,
                angle: float | None = None) -> seq.Measurement:
        """The sequencer's measurement at the robot's state (the palm's pose error angle to
        the goal's −n, with the grasp's palm x)."""
        if X is None:
            X, _ = self._arm.palm_and_jacobian(context, q_full)
        R = X.rotation().matrix()
        if angle is None:
            _, angle = palm_pose_error(R, -g.normal, g.palm_x)
        return seq.Measurement(t=context.get_time(), p=X.translation(), angle=angle,
                               z_palm=R[:, 2], force=force, dt=self._cfg.period)

    def step(self, context, state, g: ReachGoal, q_full, q_meas, q_to, force):
        if self._cfg.approach == "none":
            p, J = self._arm.hand_and_jacobian(context, q_full)
            dq = jacobian_transpose_step(J, g.p_goal - p, self._cfg.gain, self._cfg.max_step)
            s = seq.advance(g, seq.Measurement(t=context.get_time(), p=p), self._cfg, "none")
            g = s.state
            err = float(np.linalg.norm(s.target - p))
            return self.finish(context, state, g, q_full, q_meas, q_to, dq, p=p,
                               error=s.target - p, err=err, angle=None, force=force,
                               blocked="", following=False)
        return self._pose(context, state, g, q_full, q_meas, q_to, force)

    def _pose(self, context, state, g: ReachGoal, q_full, q_meas, q_to, force):
        cfg, r = self._cfg, self._r
        X, J6 = self._arm.palm_and_jacobian(context, q_full)
        R, p = X.rotation().matrix(), X.translation()
        rot, angle = palm_pose_error(R, -g.normal, g.palm_x)
        departing = g.phase == "depart"
        s = seq.advance(g, self.measure(context, g, q_full, force, X, angle), cfg)
        g = self._after_phase(s, departing, q_meas, q_to, context.get_time())
        if departing and g.phase != "depart" and (
                g.phase == "undo" or g.way_to or g.retreat_steps):
            # Off the touched surface: the joint-space way back (to the start pose, or an
            # undo's) from the next step on. Not a Jᵀ step towards the new goal now: from the
            # shifter that swept the hand into the rim (the goal's own body, against which the
            # damper left the hand free), 881 N.
            return r.commit(context, state, q_to.copy(), replace(g, p_hand=p, force=force))
        target = seq.depart_target(g, p) if g.phase == "depart" else r.target(g)
        error = target - p
        w = cfg.rotation_weight
        err = float(np.linalg.norm(np.concatenate([w * rot, error])))
        # Once within the cone, the approach keeps the palm axis it had at the pre-grasp: the
        # last degrees (often against a wrist limit) must not slow the way in.
        axis = -g.normal if g.approach_axis is None else g.approach_axis
        palm_x = g.palm_x
        if g.phase == "depart":
            axis = g.depart_axis
            if g.after_depart != "retreated":
                palm_x = None               # leaving for another goal: only the axis kept
        if g.approach_axis is not None or g.phase == "depart":
            rot, _ = palm_pose_error(R, axis, palm_x)
        w_now = w if g.phase in ("pregrasp", "depart") else w * cfg.approach_rotation_share
        dq = self._arm.pose_step(context, q_full, J6, rot, error, target, axis, w_now, cfg,
                                 palm_x)
        dq, g, following = self._way(context, g, dq, q_full, q_meas, q_to)
        dq, g = self._collision(context, g, dq, q_full, following,
                                q_to if self._cfg.mode == "commanded" else q_meas)
        if seq.PHASES[g.phase].arrived:
            return self._hold(context, state, g, q_full, q_meas, q_to, X, J6, error, angle,
                              force)
        # Progress in the approach is the palm's way along the normal, not the error to a
        # sub-goal that moves; along a planned path, the joint-space way left (rad).
        if g.phase == "approach":
            err = float((p - g.p_goal) @ g.normal)
        elif g.phase == "depart":
            err = float(np.linalg.norm(g.depart_target - p))    # the target moves out too
        elif following:
            err = way_left(q_meas, g.path, g.path_index)
        return self.finish(context, state, g, q_full, q_meas, q_to, dq, p=p, error=error,
                           err=err, angle=angle, force=force, blocked=s.blocked,
                           following=following)

    def _after_phase(self, s: seq.Step, departing: bool, q_meas, q_to, t: float) -> ReachGoal:
        """The goal state after the sequencer's step, with its events: a depart that ended
        goes by the start pose ("home") or into the undo's way ("undo")."""
        g = s.state
        if s.event == "home":
            g = replace(g, **self._r.intake.way_home(g))
        elif s.event == "undo":
            g = commands.begin_undo(self._r, g, t)
        if departing and g.phase != "depart" and g.undo_pose is not None and \
                g.undo_pose.phase in ("contact", "holding"):
            # Undo never drives the palm back into a surface in joint space (arriving on the
            # rim that way pressed 75 N): a touch's undo pose is where its depart ends, the
            # standoff out along the normal.
            g = replace(g, undo_pose=dataclasses.replace(
                g.undo_pose, q_arm=q_meas.copy(), q_command=q_to.copy(), phase="retreated"))
        return g

    def _way(self, context, g: ReachGoal, dq, q_full, q_meas, q_to):
        """(dq, goal, following): the plan's posture first, then a planned path if there is
        one, in place of the task-space step."""
        cfg = self._cfg
        if g.phase == "pregrasp" and g.q_plan is not None:
            # Plan, then execute: first straight in joint space to the feasibility check's
            # collision-free pre-grasp posture, then Jᵀ from there.
            if float(np.max(np.abs(q_meas - g.q_plan))) < paths.PLAN_TOLERANCE:
                g = replace(g, q_plan=None)
            else:
                dq = straight_step(q_to, g.q_plan, cfg.max_step)
        following = g.phase == "pregrasp" and g.path is not None
        if following:
            # Around a local minimum, or back to the start pose: the path in joint space.
            dq, g, done = paths.follow(self._arm, context, g, q_full, q_meas, q_to, cfg)
            if done:
                g = replace(g, path=None, path_ref=None, window_start=None, last_error=None,
                            way_to="", way_q=None)
                following = False
        return dq, g, following

    def _collision(self, context, g: ReachGoal, dq, q_full, following: bool, q_cmd=None):
        """Khatib's potential field in the same Jᵀ step: each arm body within the influence
        distance of the cabin or the robot's other bodies is pushed away at its closest point
        (the hand not from the goal's own body near the goal point, and not at all while it
        approaches its target). Along a planned path the terms only measure: the path keeps
        its clearance, and a corrected step would leave it."""
        cfg = self._cfg
        if not (cfg.repulsion and g.phase in ("pregrasp", "depart", "approach")):
            return dq, g
        dq, clearance, repelled = self._r.terms.repulsion(
            self._r.query(context), context, q_full, dq, exempt_hand=g.phase == "approach",
            target=g.target_body, act=not following,
            goal=(g.p_goal, g.normal) if g.normal is not None else None, q_cmd=q_cmd,
            touch=g.touch_bodies if g.phase == "approach" else (
                g.left_bodies if g.phase == "depart" else ()))
        dq = scale_to_max_step(dq, cfg.max_step)
        least = clearance if g.goal_clearance is None or clearance is None else min(
            clearance, g.goal_clearance)
        return dq, replace(g, clearance=clearance, repelled=repelled,
                           goal_clearance=least if least is not None else g.goal_clearance)

    def _hold(self, context, state, g: ReachGoal, q_full, q_meas, q_to, X, J6, error, angle,
              force):
        """Arrived (touching, or retreated): hold the command the touch stopped at (the
        press stays what the arm had on at the touch); a grasp closing with one finger on the
        object gives way towards it, a bounded step per period."""
        cfg, r, p = self._cfg, self._r, X.translation()
        arrivals = g.arrivals if g.arrived else remember(g.arrivals, q_meas)
        shifted = self._centre_on_object(context, g, X)
        if shifted is None:
            return r.commit(context, state, q_to.copy(), replace(
                g, p_hand=p, error=error, angle=angle, force=force, arrived=True,
                arrivals=arrivals))
        g = shifted
        target = r.target(g)
        rot, _ = palm_pose_error(X.rotation().matrix(), -g.normal, g.palm_x)
        dq = self._arm.pose_step(context, q_full, J6, rot, target - p, target, -g.normal,
                                 cfg.rotation_weight * cfg.approach_rotation_share, cfg,
                                 g.palm_x)
        q_new = np.clip(q_to + dq, q_meas - cfg.contact_lead, q_meas + cfg.contact_lead)
        return r.commit(context, state, np.clip(q_new, self._arm.lo, self._arm.hi), replace(
            g, p_hand=p, error=target - p, angle=angle, force=force, arrived=True,
            arrivals=arrivals))

    def _centre_on_object(self, context, g: ReachGoal, X) -> ReachGoal | None:
        """A grasp closing with exactly one finger on the object: the hold target moved
        CENTRING_STEP towards that finger's side (the palm's +y for finger a), at most
        CENTRING_LIMIT from where the palm touched; None otherwise."""
        if not (g.grasp and g.hold_target is not None):
            return None
        hand = self._r.hand_status(context)
        if hand is None:
            return None
        if hand.state != "closing" or hand.touching[0] == hand.touching[1]:
            return None
        side = 1.0 if hand.touching[0] else -1.0
        y = X.rotation().matrix()[:, 1]
        moved = g.hold_target + side * CENTRING_STEP * y
        if g.touch_point is None:
            # The first step also eases the press (back onto the surface), so the palm can
            # slide sideways.
            moved = moved + self._cfg.press_depth * g.normal
        origin = g.touch_point if g.touch_point is not None else g.hold_target
        if float(np.linalg.norm(moved - origin)) > CENTRING_LIMIT:
            return None
        return replace(g, hold_target=moved,
                       touch_point=origin if g.touch_point is not None else g.hold_target)

    def finish(self, context, state, g: ReachGoal, q_full, q_meas, q_to, dq, *, p, error,
               err, angle, force, blocked: str, following: bool):
        """The command from ``dq``: added to the base (the command, or the measured angles),
        clamped to the phase's lead (anti-windup), watched for stalls (stall.py; a planned
        way round once per goal), clamped to max_step and the joint limits; held if blocked."""
        cfg, t = self._cfg, context.get_time()
        phase = g.phase
        arrived = seq.PHASES[phase].arrived if cfg.approach != "none" else phase == "arrived"
        q_new = (q_to if cfg.mode == "commanded" else q_meas) + dq
        pinned_steps, window = g.pinned_steps, stall.Window(g.window_error, g.window_start)
        if cfg.anti_windup:
            m = seq.Measurement(t=t, p=p, arm_force=self._r.arm_force(context)
                                if phase in ("pregrasp", "depart") else 0.0)
            lead = cfg.contact_lead if seq.lead(g, m, cfg) == "contact" else cfg.max_lead
            # Leaving a surface, the lead is counted from the arm's unpressed command (the
            # measured angles plus the droop): the elbow's droop (0.034 rad) is more than
            # contact_lead, so counted from the measured angles the command could not even
            # carry the arm's weight off the shifter's ball it was leaving.
            centre = q_meas + self._arm.droop(context, q_full, q_meas) \
                if phase == "depart" else q_meas
            lead_lo, lead_hi = centre - lead, centre + lead
            is_pinned = stall.pinned(q_new, dq, lead_lo, lead_hi)
            q_new = np.clip(q_new, lead_lo, lead_hi)
            pinned_steps, window, stalled = stall.watch(
                t=t, err=err, last_error=g.last_error, pinned_steps=pinned_steps,
                window=window, is_pinned=is_pinned, watching=not arrived, angle=angle, cfg=cfg)
            blocked = blocked or stalled
            if blocked and g.repelled:
                blocked += "; a local minimum of the repulsion near " + ", ".join(
                    sorted({r.split("/")[1] for r in g.repelled}))
            if blocked and paths.can_plan(self._r.planner, g, phase):
                # Not the end yet: a planned joint-space way around, once per goal, planned
                # in the integrator's planning event (not in this step); the command holds.
                g, blocked = replace(g, plan_around=blocked), ""
                pinned_steps, window = 0, stall.Window(window.error, None)
                q_new = q_to.copy()
        if blocked:
            q_new = q_to.copy()         # hold: press with the bounded lead, do not integrate
        lo, hi = self._arm.lo, self._arm.hi
        q_new = np.clip(q_new, lo, hi)
        q_new = np.clip(q_to + np.clip(q_new - q_to, -cfg.max_step, cfg.max_step), lo, hi)
        return self._r.commit(context, state, q_new, replace(
            g, p_hand=p, error=error, angle=angle, force=force, last_error=err,
            pinned_steps=pinned_steps, window_error=window.error, window_start=window.start,
            arrived=arrived, blocked_reason=blocked, phase="blocked" if blocked else phase,
            q_free=q_new.copy() if (arrived and not blocked) else g.q_free,
            arrivals=remember(g.arrivals, q_meas) if (arrived and not blocked
                                                      and not g.arrived) else g.arrivals))
