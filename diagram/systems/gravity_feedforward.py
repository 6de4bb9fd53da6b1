"""Gravity feed-forward: the torques that hold the robot's actuated joints against gravity."""

from __future__ import annotations

from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.controllers import InverseDynamics
from pydrake.systems.framework import Diagram, DiagramBuilder
from pydrake.systems.primitives import MatrixGain


class GravityFeedForward(Diagram):
    """Gravity torques of the robot's actuated joints, added to the PD actuation: Drake's
    InverseDynamics in gravity-compensation mode (τ = −τ_g(q) for every dof of the plant),
    then Bᵀ with the columns of the robot's actuators of the actuation matrix B, which picks
    each actuator's joint (the robot's actuators drive one joint each).

    .. pydrake_system::

        name: GravityFeedForward
        input_ports:
        - robot_state
        output_ports:
        - actuation
    """

    def __init__(self, *, plant: MultibodyPlant, robot) -> None:
        super().__init__()
        builder = DiagramBuilder()
        gravity = builder.AddNamedSystem("inverse_dynamics", InverseDynamics(
            plant, InverseDynamics.InverseDynamicsMode.kGravityCompensation))
        columns = [plant.get_joint_actuator(i).input_start()
                   for i in plant.GetJointActuatorIndices(robot)]
        select = builder.AddNamedSystem("robot_actuators", MatrixGain(
            plant.MakeActuationMatrix()[:, columns].T))
        builder.Connect(gravity.get_output_port(), select.get_input_port())
        builder.ExportInput(gravity.get_input_port(), "robot_state")
        builder.ExportOutput(select.get_output_port(), "actuation")
        builder.BuildInto(self)
