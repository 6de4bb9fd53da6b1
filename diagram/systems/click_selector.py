"""Click-to-point: a pixel clicked on the displayed cloud image becomes a stamped 3-D point,
robustly estimated in the very cloud that image was made from.

``ClickToPointSelector`` is the Drake system that keeps recent clouds by stamp and resolves
clicks from a ClickQueue (the page) or from a schedule (tests, scripts). The pure parts are
beside it: the robust pick and its plane fit (``click_pick``), the grasp resolution of wheel
and handle clicks and given goals (``click_grasp``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import EventStatus, LeafSystem

from diagram.click_queue import ClickQueue
from diagram.config import BLOCK_SIZE, STAMP_TOLERANCE, STANDOFF, GraspConfig, SelectorConfig
from diagram.systems.click_grasp import HANDLE_DIRECTIONS, goal_result, resolve_grasp
from diagram.systems.click_pick import (
    CAMERA_RAY,
    PickResult,
    rejected,
    robust_pick,
)
from diagram.systems.stereo_frame import LEFT_FRAME
from diagram.systems.stereo_triangulate import cloud_from_disparity
from diagram.systems.transform_buffer import TransformBuffer
from diagram.types import (
    CLICK_MODES,
    ApproachTarget,
    CameraIntrinsics,
    Click,
    Header,
    OperatorCommand,
    OrganizedCloud,
    PointStamped,
)

RECENT_RESULTS = 256      # results kept in the status: more than a full ClickQueue
RECENT_ANSWERS = 16       # preview answers kept for the tickets


@dataclass(frozen=True, eq=False)
class _Kept:
    """A cloud as the history keeps it: its disparity instead of its xyz when it has one
    (3 of the 12 bytes a pixel's xyz takes), triangulated again, exactly, when looked up."""

    cloud: OrganizedCloud

    @staticmethod
    def of(cloud: OrganizedCloud) -> _Kept:
        if cloud.disparity is None:
            return _Kept(cloud)
        return _Kept(dataclasses.replace(cloud, xyz=_NO_XYZ))

    @property
    def stamp(self) -> float:
        return self.cloud.header.stamp

    def restore(self) -> OrganizedCloud:
        c = self.cloud
        if c.disparity is None:
            return c
        return cloud_from_disparity(c.header, c.disparity, c.rgb, c.intrinsics, c.baseline,
                                    c.disparity_sigma)

    def nbytes(self) -> int:
        c = self.cloud
        return c.xyz.nbytes + c.rgb.nbytes + (c.disparity.nbytes if c.disparity is not None
                                              else 0)


_NO_XYZ = np.empty((0, 0, 3), np.float32)


@dataclass(frozen=True, eq=False)
class _History:
    """Recent clouds by stamp (oldest first). Immutable: an update makes a new one, and a Context
    copy shares the clouds (they are read-only) instead of duplicating them."""

    clouds: tuple = ()          # of _Kept

    def __deepcopy__(self, memo):
        return self

    def newest_stamp(self) -> float | None:
        return self.clouds[-1].stamp if self.clouds else None

    def find(self, stamp: float | None, restored: dict | None = None) -> OrganizedCloud | None:
        """The cloud captured at ``stamp`` (within STAMP_TOLERANCE), the newest for None.
        ``restored`` memoises the triangulation over several lookups (one update's clicks)."""
        if not self.clouds:
            return None
        best = self.clouds[-1] if stamp is None else min(
            self.clouds, key=lambda c: abs(c.stamp - stamp))
        if stamp is not None and abs(best.stamp - stamp) > STAMP_TOLERANCE:
            return None
        if restored is None:
            return best.restore()
        if id(best) not in restored:
            restored[id(best)] = best.restore()
        return restored[id(best)]

    def nbytes(self) -> int:
        return sum(c.nbytes() for c in self.clouds)


@dataclass(frozen=True, eq=False)
class SelectorStatus:
    """What the selector's ``status`` port carries: the counts, the latest accepted point (and
    its ApproachTarget) and the most recent results (every resolved click, oldest first,
    numbered by ``seq``) so that a log or a page that looks less often than clicks arrive
    still sees every one."""

    seq: int = 0                          # clicks resolved so far (accepted or not)
    num_accepted: int = 0
    num_rejected: int = 0
    picked: PointStamped = field(default_factory=lambda: PointStamped(
        Header(-1.0, LEFT_FRAME), np.zeros(3), 0))
    recent: tuple = ()                    # the last RECENT_RESULTS PickResults
    clicks_taken: int = 0                 # ClickQueue number of the last click taken
    next_scheduled: int = 0               # index of the next scheduled click
    # The latest accepted pick with its normal (same seq, header and point as ``picked``).
    approach: ApproachTarget = field(default_factory=lambda: _no_approach(STANDOFF))
    answers: tuple = ()                   # (queue number, answer dict) of recent previews
    seeds: tuple = ()                     # wheel-mode seeds pooled: (time, stamp, frame, xyz)
    # The newest preview (Click.preview): what executing it would make the goal (seq = the
    # preview's own number, 1, 2, ...; 0 = none yet), and its result as the page shows it.
    preview: ApproachTarget = field(default_factory=lambda: _no_approach(STANDOFF))
    preview_result: PickResult | None = None
    num_previews: int = 0

    def __deepcopy__(self, memo):
        return self

    @property
    def last(self) -> PickResult | None:
        return self.recent[-1] if self.recent else None

    def since(self, seq: int) -> tuple[PickResult, ...]:
        """The results numbered above ``seq`` that are still kept, oldest first."""
        return tuple(r for r in self.recent if r.seq > seq)

    def to_dict(self) -> dict:
        return {"seq": self.seq, "accepted": self.num_accepted, "rejected": self.num_rejected,
                "last_pick": self.last.to_dict() if self.last else None}


class ClickToPointSelector(LeafSystem):
    """Resolves clicks on the cloud image into stamped 3-D points.

    .. pydrake_system::

        name: ClickToPointSelector
        input_ports:
        - point_cloud
        output_ports:
        - picked_point
        - approach_target
        - preview_target
        - kept_clouds
        - status

    Every ``config.period`` seconds an unrestricted update (1) files the input cloud by its
    stamp, keeping ``config.history`` seconds, (2) resolves the scheduled clicks that are due,
    and (3) resolves the clicks that arrived in the ClickQueue since the last update. A click
    carries the stamp of the image the operator saw; it is resolved in that cloud (not the
    newest one), so the point has that cloud's stamp and frame and nobody has to click twice.

    The update only reads the queue (clicks are numbered; the number of the last one taken is
    in the Context), so computing it twice, or on a cloned Context, loses no click. Operator
    commands in the queue are the CommandRouter's: the selector leaves them there. A per-step
    publish event answers the tickets of the clicks that the committed state has taken and
    lets them leave the queue. Both are also forced events (``CalcForcedUnrestrictedUpdate``,
    ``ForcedPublish``), so a test can fire them directly.

    ``picked_point`` is the latest accepted PointStamped (``seq`` is the pick's number, the
    same as its result's and its goal's; 0 = none yet). ``approach_target`` is the same pick
    as an ApproachTarget: the same header
    (the cloud's frame and stamp), point and seq, with the surface normal towards the camera
    (``normal_source`` "plane fit" with ``normal_sigma_deg``, or "camera ray") and
    ``standoff`` (the constructor's). ``status`` is a SelectorStatus: counts and the recent
    results, each numbered. ``preview_target``: the newest preview click (``Click.preview``)
    as the ApproachTarget executing it would give, numbered by previews (the reach never takes
    it; the PreviewCheck system checks it). See docs/architecture.md.
    """

    def __init__(self, *, config: SelectorConfig, click_queue: ClickQueue | None = None,
                 scheduled_clicks=(), block_size: int = BLOCK_SIZE, standoff: float = STANDOFF,
                 normal_radius: int | None = None, grasp: GraspConfig | None = None) -> None:
        super().__init__()
        self._grasp_cfg = grasp or GraspConfig()
        if self._grasp_cfg.handle_from not in HANDLE_DIRECTIONS:
            raise ValueError(f"handle_from={self._grasp_cfg.handle_from!r} must be one of "
                             f"{sorted(HANDLE_DIRECTIONS)}")
        if config.window_radius < 0 or config.min_support < 1 or config.depth_gate <= 0:
            raise ValueError(
                f"window_radius={config.window_radius!r} must be >= 0, min_support="
                f"{config.min_support!r} >= 1, depth_gate={config.depth_gate!r} > 0")
        if not config.period > 0:
            raise ValueError(f"period={config.period!r} must be positive")
        if isinstance(standoff, bool) or not isinstance(standoff, (int, float)) or not (
                math.isfinite(standoff) and standoff >= 0):
            raise ValueError(f"standoff={standoff!r} must be a finite distance >= 0 (m)")
        self._standoff = float(standoff)
        self._normal_radius = normal_radius
        initial = SelectorStatus(approach=_no_approach(self._standoff),
                                 preview=_no_approach(self._standoff))
        self._cfg = config
        self._queue = click_queue
        self._schedule = tuple(sorted(((float(t), c) for t, c in scheduled_clicks),
                                      key=lambda tc: tc[0]))
        for t, c in self._schedule:
            if isinstance(c, OperatorCommand):
                raise ValueError(f"scheduled {c!r} at t={t!r}: operator commands are the "
                                 f"CommandRouter's (scheduled_commands), not the selector's")
        self._block = block_size
        self._cloud_port = self.DeclareAbstractInputPort(
            "point_cloud", AbstractValue.Make(_placeholder_cloud()))
        # Optional: pooled wheel seeds from older clouds are moved into the newest cloud's frame
        # through it, and the handle's approach direction ("above") is a pelvis direction.
        self._transforms_port = self.DeclareAbstractInputPort(
            "transforms", AbstractValue.Make(TransformBuffer()))
        self._history = self.DeclareAbstractState(AbstractValue.Make(_History()))
        self._status = self.DeclareAbstractState(AbstractValue.Make(initial))
        self.DeclarePeriodicUnrestrictedUpdateEvent(config.period, 0.0, self._update)
        self.DeclareForcedUnrestrictedUpdateEvent(self._update)
        if click_queue is not None:
            # After every step, so a ticket is answered in the step its click was taken in.
            self.DeclarePerStepPublishEvent(self._answer_tickets)
            self.DeclareForcedPublishEvent(self._answer_tickets)
        self._picked_port = self.DeclareAbstractOutputPort(
            "picked_point", lambda: AbstractValue.Make(initial.picked),
            lambda ctx, out: out.set_value(self._get_status(ctx).picked),
            {self.abstract_state_ticket(self._status)})
        self._approach_port = self.DeclareAbstractOutputPort(
            "approach_target", lambda: AbstractValue.Make(initial.approach),
            lambda ctx, out: out.set_value(self._get_status(ctx).approach),
            {self.abstract_state_ticket(self._status)})
        # The clouds kept, as they are (an immutable _History): the page's hover probe looks
        # them up on the server's thread, so the process keeps one cloud history.
        self._kept_port = self.DeclareAbstractOutputPort(
            "kept_clouds", lambda: AbstractValue.Make(_History()),
            lambda ctx, out: out.set_value(ctx.get_abstract_state(self._history).get_value()),
            {self.abstract_state_ticket(self._history)})
        self._preview_port = self.DeclareAbstractOutputPort(
            "preview_target", lambda: AbstractValue.Make(initial.preview),
            lambda ctx, out: out.set_value(self._get_status(ctx).preview),
            {self.abstract_state_ticket(self._status)})
        self._status_port = self.DeclareAbstractOutputPort(
            "status", lambda: AbstractValue.Make(initial),
            lambda ctx, out: out.set_value(self._get_status(ctx)),
            {self.abstract_state_ticket(self._status)})

    def point_cloud_input_port(self):
        return self._cloud_port

    def transforms_input_port(self):
        return self._transforms_port

    def picked_point_output_port(self):
        return self._picked_port

    def approach_target_output_port(self):
        return self._approach_port

    def kept_clouds_output_port(self):
        return self._kept_port

    def preview_target_output_port(self):
        return self._preview_port

    def status_output_port(self):
        return self._status_port

    @property
    def standoff(self) -> float:
        return self._standoff

    def history_nbytes(self, context) -> int:
        """Bytes of the clouds the selector keeps (for the memory benchmark)."""
        return context.get_abstract_state(self._history).get_value().nbytes()

    def _get_status(self, context) -> SelectorStatus:
        return context.get_abstract_state(self._status).get_value()

    def resolve(self, history: _History, click: Click, restored: dict | None = None
                ) -> PickResult:
        """Looks the click's image up by stamp and picks in that cloud."""
        if click.image_stamp is not None:
            stamp = click.image_stamp
            if isinstance(stamp, bool) or not isinstance(stamp, (int, float)) or not math.isfinite(
                    float(stamp)):
                return rejected(f"stamp={stamp!r} must be a finite number of seconds", click)
        cloud = history.find(click.image_stamp, restored)
        if cloud is None:
            if not history.clouds:
                return rejected("no stereo cloud has arrived yet", click)
            oldest, newest = history.clouds[0].stamp, history.clouds[-1].stamp
            return rejected(f"no cloud stamped {click.image_stamp:.4f} s (within "
                            f"{STAMP_TOLERANCE * 1000:g} ms): clouds kept cover [{oldest:.4f}, "
                            f"{newest:.4f}] s (history={self._cfg.history} s)", click)
        return robust_pick(cloud, click, self._cfg, self._block, self._normal_radius)

    def _cloud_of(self, history: _History, result: PickResult, restored: dict) -> OrganizedCloud:
        return history.find(result.image_stamp, restored)

    def resolve_grasp(self, cloud: OrganizedCloud, click: Click, result: PickResult,
                      seeds: tuple, buffer: TransformBuffer | None, now: float
                      ) -> tuple[PickResult, tuple]:
        """``click_grasp.resolve_grasp`` with this selector's grasp config and standoff."""
        return resolve_grasp(cloud, click, result, seeds, buffer, now, self._grasp_cfg,
                             self._standoff)

    def _update(self, context, state):
        history = context.get_abstract_state(self._history).get_value()
        status = self._get_status(context)
        filed = self._file(history, self._cloud_port.Eval(context))
        if filed is not None:
            history = filed
            state.get_mutable_abstract_state(self._history).set_value(history)
        now = context.get_time()
        due, next_scheduled, taken = self._due(status, now)
        if not due:
            return EventStatus.Succeeded() if filed is not None else EventStatus.DidNothing()
        buffer = (self._transforms_port.Eval(context)
                  if self._transforms_port.HasValue(context) else None)
        restored: dict = {}
        for click, index in due:
            result, kept_seeds = self._resolve_click(history, click, restored, status.seeds,
                                                     buffer, now)
            if getattr(click, "preview", False):
                status = self._with_preview(status, result, index)
            else:
                status = self._with_pick(status, result, index, kept_seeds)
        state.get_mutable_abstract_state(self._status).set_value(dataclasses.replace(
            status, clicks_taken=taken, next_scheduled=next_scheduled))
        return EventStatus.Succeeded()

    def _file(self, history: _History, cloud: OrganizedCloud) -> _History | None:
        """The history with ``cloud`` filed by its stamp (and the clouds older than
        ``config.history`` dropped), None when it holds nothing newer."""
        newest = history.newest_stamp()
        if cloud.header.stamp < 0 or (newest is not None
                                      and cloud.header.stamp <= newest + STAMP_TOLERANCE):
            return None
        horizon = cloud.header.stamp - self._cfg.history - STAMP_TOLERANCE
        return _History(tuple(c for c in history.clouds if c.stamp >= horizon)
                        + (_Kept.of(cloud),))

    def _due(self, status: SelectorStatus, now: float
             ) -> tuple[list[tuple[Click, int | None]], int, int]:
        """(the clicks to resolve now: the scheduled ones due, then those the queue has beyond
        the last one taken, each with its queue number or None; the next scheduled index; the
        queue number of the last click taken)."""
        due: list[tuple[Click, int | None]] = []
        n = status.next_scheduled
        while n < len(self._schedule) and self._schedule[n][0] <= now + STAMP_TOLERANCE:
            due.append((self._schedule[n][1], None))
            n += 1
        taken = status.clicks_taken
        if self._queue is not None:
            for index, click in self._queue.pending(taken, kind="click", at=now):
                due.append((click, index))
                taken = index
        return due, n, taken

    def _with_preview(self, status: SelectorStatus, result: PickResult, index: int | None
                      ) -> SelectorStatus:
        """A preview resolved: the same resolution as executing it, but no goal, no pick number,
        no seed."""
        num = status.num_previews + 1
        target = (self._target_of(result, num) if result.accepted
                  else dataclasses.replace(status.preview, seq=num))
        preview_result = dataclasses.replace(
            result, seq=0, click_index=index,
            normal=target.normal if result.accepted else result.normal)
        answers = status.answers
        if index is not None:
            answers = (answers + ((index, {**preview_result.to_dict(), "preview": True,
                                           "preview_seq": num}),))[-RECENT_ANSWERS:]
        return dataclasses.replace(status, num_previews=num, preview=target,
                                   preview_result=preview_result, answers=answers)

    def _with_pick(self, status: SelectorStatus, result: PickResult, index: int | None,
                   seeds: tuple) -> SelectorStatus:
        """A click to execute resolved: numbered, and the goal if it is accepted."""
        seq = status.seq + 1
        if result.accepted:
            # One click, one number: the goal made of pick #seq is goal seq #seq.
            approach = self._target_of(result, seq)
            picked = PointStamped(approach.header, approach.point, seq)
            # The normal as the port carries it (ApproachTarget normalizes it again).
            result = dataclasses.replace(result, point=picked, normal=approach.normal)
            changes = dict(num_accepted=status.num_accepted + 1, approach=approach,
                           picked=picked)
        else:
            changes = dict(num_rejected=status.num_rejected + 1)
        recent = (status.recent + (dataclasses.replace(result, seq=seq, click_index=index),)
                  )[-RECENT_RESULTS:]
        return dataclasses.replace(status, seq=seq, seeds=seeds, recent=recent, **changes)

    def _resolve_click(self, history: _History, click: Click, restored: dict, seeds: tuple,
                       buffer, now: float) -> tuple[PickResult, tuple]:
        """One click's result (the robust pick, then for a grasp mode the fit) and the wheel
        seeds to keep if it is executed."""
        if "goal" in click.extra:           # a goal given as a point (PICKREACH_GOAL_IN)
            return goal_result(click, buffer, now), seeds
        mode = getattr(click, "mode", "point")
        if mode not in CLICK_MODES:
            return rejected(f"mode={mode!r} must be one of {', '.join(CLICK_MODES)}",
                            click), seeds
        result = self.resolve(history, click, restored)
        if result.accepted and mode != "point":
            return self.resolve_grasp(self._cloud_of(history, result, restored), click, result,
                                      seeds, buffer, now)
        return dataclasses.replace(result, mode=mode), seeds

    def _target_of(self, result: PickResult, seq: int) -> ApproachTarget:
        """The ApproachTarget an accepted result makes, numbered ``seq``."""
        if result.grasp is not None:
            return dataclasses.replace(result.grasp, seq=seq)
        return ApproachTarget(result.point.header, result.point.point, result.normal,
                              result.normal_source, result.normal_sigma_deg, self._standoff, seq)

    def _answer_tickets(self, context):
        status = self._get_status(context)
        first = self._queue.first_index(kind="click")
        if first is None or first > status.clicks_taken:
            return EventStatus.DidNothing()
        results = {r.click_index: r.to_dict() for r in status.recent
                   if r.click_index is not None}
        results.update(status.answers)
        self._queue.commit(status.clicks_taken, results, kind="click")
        return EventStatus.Succeeded()


def _no_approach(standoff: float) -> ApproachTarget:
    """The approach_target before the first accepted pick (seq 0, stamp -1, the camera's -z)."""
    return ApproachTarget(Header(-1.0, LEFT_FRAME), np.zeros(3), np.array([0.0, 0.0, -1.0]),
                          CAMERA_RAY, None, standoff, 0)


def _placeholder_cloud() -> OrganizedCloud:
    k = CameraIntrinsics(1, 1, 1.0, 1.0, 0.0, 0.0)
    return OrganizedCloud(Header(-1.0, LEFT_FRAME), np.full((1, 1, 3), np.nan, np.float32),
                          np.zeros((1, 1, 3), np.uint8), k)

