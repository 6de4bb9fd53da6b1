"""Stall and pin detection: when a reach that is not getting anywhere ends "blocked".

Two watches, pure functions of the step's numbers:

- pinned: most of the step pushes joints further past their lead limits (the hand presses on
  something) while the error does not fall by progress_eps, for PINNED_STEPS steps in a row;
- no progress: over each stall_time window the watched quantity (the task error, the palm's
  way along the normal in the approach, the joint-space way left along a path) falls by less
  than stall_progress.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PINNED_STEPS = 3            # steps in a row pinned at the lead limit: pressing on an obstacle


@dataclass(frozen=True)
class Window:
    """A progress window: the watched value at its start and the start's time (None: none)."""

    error: float | None
    start: float | None


def pinned(q_new: np.ndarray, dq: np.ndarray, lead_lo: np.ndarray, lead_hi: np.ndarray
           ) -> bool:
    """Most of the step ``dq`` (by norm) pushes joints further past their lead limits (a step
    that backs off is not pinned)."""
    pushing = ((q_new >= lead_hi) & (dq > 0)) | ((q_new <= lead_lo) & (dq < 0))
    norm = float(np.linalg.norm(dq))
    return norm > 0 and float(np.linalg.norm(dq[pushing])) > 0.5 * norm


def window_stall(window: Window, t: float, value: float, stall_time: float,
                 stall_progress: float) -> tuple[Window, Window | None]:
    """(the window after this step, the window that just closed if the value fell by less
    than stall_progress over it, else None). The window restarts at every close."""
    if window.start is None:
        return Window(value, t), None
    if t - window.start < stall_time - 1e-9:
        return window, None
    return Window(value, t), (window if window.error - value < stall_progress else None)


def watch(*, t: float, err: float, last_error: float | None, pinned_steps: int,
          window: Window, is_pinned: bool, watching: bool, angle: float | None, cfg
          ) -> tuple[int, Window, str]:
    """One step of both watches on the task error ``err``: (pinned steps, window, why the goal
    is blocked or ""). Not ``watching`` (arrived): the counts restart."""
    progress = (last_error - err) if last_error is not None else 1.0
    pinned_steps = pinned_steps + 1 if (is_pinned and watching
                                        and progress < cfg.progress_eps) else 0
    blocked = ""
    if not watching:
        window = Window(err, t)
    else:
        window, stalled = window_stall(window, t, err, cfg.stall_time, cfg.stall_progress)
        if stalled is not None:
            blocked = (f"no progress: the error went from {stalled.error * 1000:.1f} "
                       f"to {err * 1000:.1f} mm in the last {t - stalled.start:.1f} s "
                       f"(less than stall_progress={cfg.stall_progress * 1000:g} mm "
                       f"per stall_time={cfg.stall_time:g} s)")
            if angle is not None and angle > cfg.approach_cone_deg:
                blocked += (f"; the palm is {angle:.0f}° off the approach axis "
                            f"(cone {cfg.approach_cone_deg:g}°)")
            else:
                blocked += ": an obstacle or a joint limit is in the way"
    if pinned_steps >= PINNED_STEPS and not blocked:
        blocked = (f"pressing on an obstacle: the command has led the measured angles "
                   f"by max_lead={cfg.max_lead:g} rad for {pinned_steps} steps and the "
                   f"error stays at {err * 1000:.1f} mm")
    return pinned_steps, window, blocked
