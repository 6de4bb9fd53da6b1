"""The reach as a Drake Diagram: ``ReachController`` (name ``reach``) wires the goal intake
(GoalIntakeSystem, ``intake``) to the Jacobian-transpose integrator (``integrator``) and
exports the ports build.py connects, so the rest of the diagram sees one system.

```
 goal ─────────────► intake ── verdict ──► integrator ──► desired_state, status
      └──────────────────────────────────►┘ (a goal at a step's instant: the step waits)
 transforms ──► intake       ◄─ goal_state ─┘   ▲ contact_results, operator_command,
 robot_state, query_object ──► both            │ hand_status
```

The intake's verdict depends on its state only and the integrator's goal_state on its own,
so the loop between them has no direct feed-through.
"""

from __future__ import annotations

from pydrake.systems.framework import Diagram, DiagramBuilder

from diagram.config import ReachConfig
from diagram.reach.goal_intake_system import GoalIntakeSystem
from diagram.reach.integrator import JacobianTransposeIntegrator

SHARED_INPUTS = ("robot_state", "query_object")
INTEGRATOR_INPUTS = ("contact_results", "operator_command", "hand_status")


class ReachController(Diagram):
    """The intake and the integrator (module docstring). ``feasibility`` (a
    PregraspFeasibility), ``worker`` (a FeasibilityWorker, real-time mode) are the intake's,
    ``planner`` (an ArmPathPlanner) the integrator's."""

    def __init__(self, *, plant, config: ReachConfig, feasibility=None, planner=None,
                 worker=None) -> None:
        super().__init__()
        builder = DiagramBuilder()
        self.integrator = builder.AddNamedSystem(
            "integrator", JacobianTransposeIntegrator(plant=plant, config=config,
                                                      planner=planner))
        self.intake = builder.AddNamedSystem("intake", GoalIntakeSystem(
            plant=plant, config=config, robot_bodies=self.integrator.robot_bodies,
            feasibility=feasibility, worker=worker))
        builder.Connect(self.intake.verdict_output_port(),
                        self.integrator.verdict_input_port())
        builder.Connect(self.integrator.goal_state_output_port(),
                        self.intake.reach_goal_input_port())
        index = builder.ExportInput(self.intake.goal_input_port(), "goal")
        builder.ConnectInput(index, self.integrator.goal_input_port())
        builder.ExportInput(self.intake.transforms_input_port(), "transforms")
        for name in SHARED_INPUTS:
            index = builder.ExportInput(self.intake.GetInputPort(name), name)
            builder.ConnectInput(index, self.integrator.GetInputPort(name))
        for name in INTEGRATOR_INPUTS:
            builder.ExportInput(self.integrator.GetInputPort(name), name)
        builder.ExportOutput(self.integrator.desired_state_output_port(), "desired_state")
        builder.ExportOutput(self.integrator.status_output_port(), "status")
        builder.BuildInto(self)

    # ------------------------------------------------------------------ ports
    def goal_input_port(self):
        return self.GetInputPort("goal")

    def transforms_input_port(self):
        return self.GetInputPort("transforms")

    def robot_state_input_port(self):
        return self.GetInputPort("robot_state")

    def contact_results_input_port(self):
        return self.GetInputPort("contact_results")

    def query_object_input_port(self):
        return self.GetInputPort("query_object")

    def operator_command_input_port(self):
        return self.GetInputPort("operator_command")

    def hand_status_input_port(self):
        return self.GetInputPort("hand_status")

    def desired_state_output_port(self):
        return self.GetOutputPort("desired_state")

    def status_output_port(self):
        return self.GetOutputPort("status")

    # ------------------------------------------------------------------ the integrator's
    def integrator_context(self, context):
        """The integrator's Context in ``context`` (this diagram's)."""
        return self.GetSubsystemContext(self.integrator, context)

    def intake_context(self, context):
        return self.GetSubsystemContext(self.intake, context)

    def command(self, context):
        """The latest integrated joint command (the end of the current smooth move)."""
        return self.integrator.command(self.integrator_context(context))

    def goal_state(self, context):
        return self.integrator.goal_state(self.integrator_context(context))

    def verdict(self, context):
        """The intake's latest verdict (GoalVerdict)."""
        return self.intake.verdict(self.intake_context(context))

    def hand_and_jacobian(self, context, q_full):
        return self.integrator.hand_and_jacobian(self.integrator_context(context), q_full)

    def palm_and_jacobian(self, context, q_full):
        return self.integrator.palm_and_jacobian(self.integrator_context(context), q_full)

    @property
    def joint_limits(self):
        return self.integrator.joint_limits

    @property
    def _q_idx(self):
        return self.integrator.arm.q_idx

    @property
    def arm(self):
        """The integrator's ArmModel (its methods take the integrator's Context)."""
        return self.integrator.arm

    @property
    def config(self) -> ReachConfig:
        return self.integrator.config

    @property
    def planner(self):
        return self.integrator.planner

    @property
    def _worker(self):
        return self.intake.worker

    def close(self) -> None:
        """Ends the feasibility worker's process (real-time mode), if there is one."""
        self.intake.close()
