"""The preview's verdict before Enter: would the reach take this target, or refuse it?

The page previews a click before executing it. The selector resolves a preview exactly as it
would resolve the click (the robust pick, and in wheel and handle modes the fit and the grasp
it gives) and publishes it on ``preview_target``. This system makes of it what the reach's
goal intake makes of a goal: the point and normal in ``pelvis`` at the pick's stamp (through
the TransformBuffer), the grasp's palm x in the sense nearer the palm's x now, the bodies the
touch may come near (the reach's own intake code, diagram/reach/intake.py: a point on the
robot's own body is refused as the reach refuses it), and the plan-before-execute verdict of
the same ``PregraspFeasibility`` the reach asks. The page enables Execute only for a verdict
that says the goal is taken.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

from pydrake.common.value import AbstractValue
from pydrake.systems.framework import EventStatus, LeafSystem

from diagram.config import ReachConfig
from diagram.reach.intake import TOUCH_RADIUS, BodiesAt, IntakeInputs, on_robot_reason
from diagram.systems.scratch import scratch_context
from diagram.systems.transform_buffer import TransformError
from diagram.types import ApproachTarget

PELVIS = "pelvis"
PALM_FRAME = "r_palm"


@dataclass(frozen=True)
class PreviewVerdict:
    """What executing preview ``seq`` would do: ``taken`` (the reach would take the goal) or
    refused with ``reason``; the goal, pre-grasp and normal in pelvis; the check's time."""

    seq: int = 0
    taken: bool | None = None          # None: no preview yet
    reason: str = ""
    goal_pelvis: tuple | None = None
    pregrasp_pelvis: tuple | None = None
    normal_pelvis: tuple | None = None
    grasp: str = ""
    checked: bool = False              # the feasibility check ran (it is on in the config)
    seconds: float = 0.0               # the check's wall time (reported, never decided on)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


class PreviewCheck(LeafSystem):
    """The reach's goal intake and feasibility check, run on the preview target.

    .. pydrake_system::

        name: PreviewCheck
        input_ports:
        - preview_target
        - transforms
        - robot_state
        - query_object (optional: the bodies the touch may come near)
        output_ports:
        - verdict

    A periodic unrestricted update (``period``) checks a preview whose seq it has not checked
    yet and keeps the verdict in its state; computed again, it checks the same preview again
    and gets the same verdict (the check is deterministic).
    """

    def __init__(self, *, plant, config: ReachConfig, feasibility=None, period: float = 0.05,
                 touch_radius: float = TOUCH_RADIUS, robot_bodies=()) -> None:
        super().__init__()
        if not period > 0:
            raise ValueError(f"period={period!r} must be positive")
        self._cfg = config
        self._feasibility = feasibility
        self._in = IntakeInputs(self, plant, "preview_target", PELVIS, PALM_FRAME,
                                BodiesAt(plant, robot_bodies, touch_radius))
        self._feasibility_scratch = (feasibility.declare_context(self)
                                     if feasibility is not None else None)
        self._verdict = self.DeclareAbstractState(AbstractValue.Make(PreviewVerdict()))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, 0.0, self._update)
        self._verdict_port = self.DeclareAbstractOutputPort(
            "verdict", lambda: AbstractValue.Make(PreviewVerdict()),
            lambda ctx, out: out.set_value(self.verdict(ctx)),
            {self.abstract_state_ticket(self._verdict)})

    def preview_target_input_port(self):
        return self._in.goal

    def transforms_input_port(self):
        return self._in.transforms

    def robot_state_input_port(self):
        return self._in.state

    def query_object_input_port(self):
        return self._in.query

    def verdict_output_port(self):
        return self._verdict_port

    def verdict(self, context) -> PreviewVerdict:
        return context.get_abstract_state(self._verdict).get_value()

    def _update(self, context, state):
        if not self._in.goal.HasValue(context):
            return EventStatus.DidNothing()
        target = self._in.goal.Eval(context)
        if target.seq <= 0 or target.seq == self.verdict(context).seq:
            return EventStatus.DidNothing()
        state.get_mutable_abstract_state(self._verdict).set_value(self.check(context, target))
        return EventStatus.Succeeded()

    def check(self, context, target: ApproachTarget) -> PreviewVerdict:
        """The verdict on ``target`` (a preview; seq > 0), as the reach would give it: the
        reach's own intake (diagram.reach.intake.take), then the same feasibility check."""
        seq = target.seq
        if target.header.stamp < 0:
            return PreviewVerdict(seq, False, "the preview was rejected by the selector")
        cfg = self._cfg
        q_full = self._in.q_full(context)
        try:
            got = self._in.take(context, target, cfg.approach)
        except TransformError as e:
            return PreviewVerdict(seq, False, f"the goal would be rejected: {e}")
        p, n = got.p, got.n
        approach = cfg.approach != "none"
        pre = p + cfg.standoff * n if approach else p
        common = dict(seq=seq, goal_pelvis=tuple(p), pregrasp_pelvis=tuple(pre),
                      normal_pelvis=tuple(n) if approach else None, grasp=target.grasp)
        if got.on_robot and approach:
            return PreviewVerdict(taken=False, reason=(
                "the reach would refuse it before moving: "
                + on_robot_reason(seq, got.on_robot).split(": ", 1)[1]), **common)
        if self._feasibility is None:
            return PreviewVerdict(taken=True, reason="taken (no feasibility check configured)",
                                  **common)
        t0 = time.perf_counter()
        result = self._feasibility.check(
            scratch_context(self._feasibility_scratch, context), q_full, pre,
            n if approach else None, got.palm_x, contact_point=p if approach else None,
            target_bodies=got.touch)
        reason = "the reach would take it" if result.feasible else (
            f"the reach would refuse it before moving: {result.reason}")
        return PreviewVerdict(taken=bool(result.feasible), reason=reason, checked=True,
                              seconds=time.perf_counter() - t0, **common)
