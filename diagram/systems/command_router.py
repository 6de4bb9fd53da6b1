"""Operator commands (stop, undo, open, close) from the one door into the diagram, numbered and
passed on to the reach and the hand.

The ClickQueue carries clicks and commands in arrival order; the ClickToPointSelector takes
the clicks, the ``CommandRouter`` the commands.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from pydrake.common.value import AbstractValue
from pydrake.systems.framework import EventStatus, LeafSystem

from diagram.click_queue import ClickQueue
from diagram.config import STAMP_TOLERANCE
from diagram.types import OperatorCommand

RECENT_ANSWERS = 16       # answers kept for the tickets (commands taken in one period, at most)


@dataclass(frozen=True, eq=False)
class RouterStatus:
    """What the router's ``status`` port carries: the newest accepted command (``seq`` counts
    them, 0 = none yet), the answers to the recent commands as (queue number, answer dict),
    the queue number of the last command taken and the index of the next scheduled one."""

    command: OperatorCommand = field(default_factory=lambda: OperatorCommand("stop", 0))
    answers: tuple = ()
    taken: int = 0
    next_scheduled: int = 0
    num_rejected: int = 0

    def __deepcopy__(self, memo):
        return self                # immutable: Context copies may share it


def route(command: OperatorCommand, kind: str, source: str) -> tuple[OperatorCommand, dict]:
    """One command of ``kind`` after ``command``: (the command now in force, the answer)."""
    if kind in OperatorCommand.KINDS:
        command = OperatorCommand(kind, command.seq + 1, source)
        return command, {"accepted": True, "command": kind, "seq": command.seq, "reason": ""}
    return command, {"accepted": False, "command": kind, "seq": None,
                     "reason": f"unknown command {kind!r}; known: "
                               f"{', '.join(OperatorCommand.KINDS)}"}


class CommandRouter(LeafSystem):
    """Takes the operator's commands from a ClickQueue (and a schedule) and puts the newest on
    ``operator_command``, numbered, for the reach and the hand.

    .. pydrake_system::

        name: CommandRouter
        output_ports:
        - operator_command
        - status

    Every ``period`` seconds an unrestricted update routes the commands that arrived since the
    last one taken (the queue number is in the Context: the update only reads the queue, so
    computing it twice or on a cloned Context loses nothing) and the scheduled ones that are
    due: a known kind (OperatorCommand.KINDS) becomes the command in force with the next
    ``seq``; an unknown one is answered with the kinds known and changes nothing. A per-step
    publish answers the tickets of the commands the committed state has taken. Both are also
    forced events. The selector's period is the one to use: a command then reaches the reach
    in the same update as a click that arrived with it.
    """

    def __init__(self, *, period: float, click_queue: ClickQueue | None = None,
                 scheduled_commands=()) -> None:
        super().__init__()
        if not period > 0:
            raise ValueError(f"period={period!r} must be positive")
        schedule = tuple(sorted(((float(t), c) for t, c in scheduled_commands),
                                key=lambda tc: tc[0]))
        for t, c in schedule:
            if not isinstance(c, OperatorCommand):
                raise ValueError(f"scheduled command at t={t!r} is {c!r}: an OperatorCommand "
                                 f"is needed")
        self._schedule = schedule
        self._queue = click_queue
        self._status = self.DeclareAbstractState(AbstractValue.Make(RouterStatus()))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, 0.0, self._update)
        self.DeclareForcedUnrestrictedUpdateEvent(self._update)
        if click_queue is not None:
            self.DeclarePerStepPublishEvent(self._answer_tickets)
            self.DeclareForcedPublishEvent(self._answer_tickets)
        ticket = {self.abstract_state_ticket(self._status)}
        self._command_port = self.DeclareAbstractOutputPort(
            "operator_command", lambda: AbstractValue.Make(RouterStatus().command),
            lambda ctx, out: out.set_value(self.get_status(ctx).command), ticket)
        self._status_port = self.DeclareAbstractOutputPort(
            "status", lambda: AbstractValue.Make(RouterStatus()),
            lambda ctx, out: out.set_value(self.get_status(ctx)), ticket)

    def operator_command_output_port(self):
        return self._command_port

    def status_output_port(self):
        return self._status_port

    def get_status(self, context) -> RouterStatus:
        return context.get_abstract_state(self._status).get_value()

    def _update(self, context, state):
        status = self.get_status(context)
        due: list[tuple[OperatorCommand, int | None]] = []
        n = status.next_scheduled
        while n < len(self._schedule) and self._schedule[n][0] <= (
                context.get_time() + STAMP_TOLERANCE):
            due.append((self._schedule[n][1], None))
            n += 1
        taken = status.taken
        if self._queue is not None:
            for index, command in self._queue.pending(taken, kind="command",
                                                      at=context.get_time()):
                due.append((command, index))
                taken = index
        if not due:
            return EventStatus.DidNothing()
        command, answers, rejected = status.command, list(status.answers), status.num_rejected
        for item, index in due:
            command, answer = route(command, item.kind, item.source)
            rejected += not answer["accepted"]
            if index is not None:
                answers.append((index, answer))
        state.get_mutable_abstract_state(self._status).set_value(RouterStatus(
            command=command, answers=tuple(answers[-RECENT_ANSWERS:]), taken=taken,
            next_scheduled=n, num_rejected=rejected))
        return EventStatus.Succeeded()

    def _answer_tickets(self, context):
        status = self.get_status(context)
        first = self._queue.first_index(kind="command")
        if first is None or first > status.taken:
            return EventStatus.DidNothing()
        self._queue.commit(status.taken, dict(status.answers), kind="command")
        return EventStatus.Succeeded()
