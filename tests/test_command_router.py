"""CommandRouter: the operator's stop/undo/open/close from the clicks' door, numbered, answered
once, and the clicks left to the selector."""

from __future__ import annotations

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from diagram.click_queue import ClickQueue
from diagram.config import SelectorConfig
from diagram.systems.click_selector import ClickToPointSelector
from diagram.systems.command_router import CommandRouter
from diagram.systems.stereo_frame import LEFT_FRAME
from diagram.types import CameraIntrinsics, Click, Header, OperatorCommand, OrganizedCloud

PERIOD = 0.05


def _rig(queue=None, scheduled=()):
    builder = DiagramBuilder()
    router = builder.AddNamedSystem("commands", CommandRouter(
        period=PERIOD, click_queue=queue, scheduled_commands=scheduled))
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    sim = Simulator(diagram, context)
    sim.Initialize()
    return router, sim, router.GetMyContextFromRoot(context)


def test_commands_are_numbered_in_order_and_every_ticket_is_answered_once():
    queue = ClickQueue()
    router, sim, rc = _rig(queue)
    tickets = [queue.put(OperatorCommand(kind, source="test"))
               for kind in ("stop", "dance", "undo")]
    sim.AdvanceTo(PERIOD + 1e-6)
    command = router.operator_command_output_port().Eval(rc)
    assert (command.kind, command.seq, command.source) == ("undo", 2, "test")
    answers = [t.wait(0) for t in tickets]
    assert answers[0] == {"accepted": True, "command": "stop", "seq": 1, "reason": ""}
    assert not answers[1]["accepted"] and answers[1]["seq"] is None
    assert "unknown command 'dance'" in answers[1]["reason"]
    assert "stop, undo, open, close" in answers[1]["reason"]
    assert answers[2]["accepted"] and answers[2]["seq"] == 2
    assert len(queue) == 0
    status = router.status_output_port().Eval(rc)
    assert status.taken == tickets[-1].index and status.num_rejected == 1


def test_an_update_that_is_not_committed_consumes_no_command():
    queue = ClickQueue()
    router, sim, rc = _rig(queue)
    ticket = queue.put(OperatorCommand("stop", source="test"))
    for _ in range(2):
        state = router.GetMyMutableContextFromRoot(
            sim.get_context().Clone()).get_mutable_state()
        router.CalcForcedUnrestrictedUpdate(rc, state)
        seen = state.get_abstract_state().get_value(0).get_value()
        assert seen.command.seq == 1 and seen.taken == ticket.index
    assert len(queue) == 1 and not ticket.done()
    assert router.operator_command_output_port().Eval(rc).seq == 0
    sim.AdvanceTo(PERIOD + 1e-6)
    assert router.operator_command_output_port().Eval(rc).seq == 1
    assert ticket.wait(0)["seq"] == 1 and len(queue) == 0


def test_the_router_leaves_the_clicks_and_the_selector_the_commands():
    queue = ClickQueue()
    router, sim, rc = _rig(queue)
    click = queue.put(Click(10.0, 20.0, 0.0, "test"))
    stop = queue.put(OperatorCommand("stop", source="test"))
    sim.AdvanceTo(PERIOD + 1e-6)
    assert stop.wait(0)["accepted"] and not click.done()
    assert [c for _, c in queue.pending(0)] == [click.click]
    # The selector alone (no cloud yet): it answers the click and leaves a command queued.
    selector = ClickToPointSelector(config=SelectorConfig(), click_queue=queue)
    sc = selector.CreateDefaultContext()
    no_cloud = OrganizedCloud(Header(-1.0, LEFT_FRAME), np.full((1, 1, 3), np.nan, np.float32),
                              np.zeros((1, 1, 3), np.uint8),
                              CameraIntrinsics(1, 1, 1.0, 1.0, 0.0, 0.0))
    selector.point_cloud_input_port().FixValue(sc, no_cloud)
    held = queue.put(OperatorCommand("undo", source="test"))
    state = sc.get_mutable_state()
    selector.CalcForcedUnrestrictedUpdate(sc, state)
    sc.SetAbstractState(1, state.get_abstract_state().get_value(1).get_value())
    selector.ForcedPublish(sc)
    assert click.done() and "no stereo cloud" in click.wait(0)["reason"]
    assert not held.done() and [c for _, c in queue.pending(0)] == [held.click]


def test_scheduled_commands_are_routed_when_due():
    router, sim, rc = _rig(None, [(0.2, OperatorCommand("open", source="script")),
                                  (0.1, OperatorCommand("stop", source="script"))])
    sim.AdvanceTo(0.12)
    assert router.operator_command_output_port().Eval(rc).kind == "stop"
    sim.AdvanceTo(0.22)
    command = router.operator_command_output_port().Eval(rc)
    assert (command.kind, command.seq, command.source) == ("open", 2, "script")


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="period=0"):
        CommandRouter(period=0)
    with pytest.raises(ValueError, match="OperatorCommand is needed"):
        CommandRouter(period=PERIOD, scheduled_commands=[(0.1, Click(1.0, 2.0))])
    with pytest.raises(ValueError, match="CommandRouter"):
        ClickToPointSelector(config=SelectorConfig(),
                             scheduled_clicks=[(0.1, OperatorCommand("stop"))])
    with pytest.raises(ValueError, match="kind='typo'"):
        queue = ClickQueue()
        queue.put(Click(1.0, 2.0))
        queue.pending(0, kind="typo")


def test_readers_at_one_time_split_one_arrival_order_between_them():
    """The selector reads the clicks, then a command arrives, then the router reads at the same
    simulated time: the command waits for the next reading, so it is never taken before the
    click that came first (and an uncommitted reading repeated at that time sees the same)."""
    queue = ClickQueue()
    click = queue.put(Click(1.0, 2.0, 0.0, "test"))
    assert queue.pending(0, kind="click", at=1.0) == [(click.index, click.click)]
    stop = queue.put(OperatorCommand("stop", source="test"))
    assert queue.pending(0, kind="command", at=1.0) == []
    assert queue.pending(0, kind="click", at=1.0) == [(click.index, click.click)]
    assert queue.pending(0, kind="command", at=1.02) == [(stop.index, stop.click)]
    assert queue.pending(0) == [(click.index, click.click), (stop.index, stop.click)]
    queue.commit(stop.index, {stop.index: {"accepted": True}}, kind="command")
    assert stop.done() and not click.done() and queue.first_index(kind="click") == click.index
    assert queue.first_index(kind="command") is None
    with pytest.raises(ValueError, match="kind='typo'"):
        queue.first_index(kind="typo")
