"""The page's bridge now lives in the diagram (diagram/page_publisher.py: the PagePublisher
LeafSystem and what /api/status shows); its names stay importable from here."""

from __future__ import annotations

from diagram.page_publisher import (
    BASE_FRAME,
    CAMERA_FRAME,
    OUTCOMES_KEPT,
    RATE_WINDOW,
    PagePublisher,
    goal_outcome,
    page_status,
)


def statuses(built, context):
    """(SelectorStatus or None, ReachStatus or None) read from the systems' status ports."""
    sel, reach = built.systems.get("selector"), built.systems.get("reach")
    return (sel.status_output_port().Eval(sel.GetMyContextFromRoot(context)) if sel else None,
            reach.status_output_port().Eval(reach.GetMyContextFromRoot(context))
            if reach else None)


__all__ = ["BASE_FRAME", "CAMERA_FRAME", "OUTCOMES_KEPT", "RATE_WINDOW", "PagePublisher",
           "goal_outcome", "page_status", "statuses"]
