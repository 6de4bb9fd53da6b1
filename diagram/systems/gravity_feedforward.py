"""Gravity feed-forward: the torques that hold the robot's actuated joints against gravity."""

from __future__ import annotations

from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import JointActuatorIndex
from pydrake.systems.framework import BasicVector, LeafSystem

from diagram.systems.scratch import declare_scratch_plant_context, scratch_context


class GravityFeedForward(LeafSystem):
    """Gravity torques of the robot's actuated joints, added to the PD actuation.

    .. pydrake_system::

        name: GravityFeedForward
        input_ports:
        - robot_state
        output_ports:
        - actuation
    """

    def __init__(self, *, plant: MultibodyPlant, robot) -> None:
        super().__init__()
        self._plant = plant
        self._robot = robot
        nu = plant.num_actuated_dofs(robot)
        # Gravity torque of each actuator's joint, in the robot's actuator order.
        self._v_rows = [plant.get_joint_actuator(JointActuatorIndex(int(i))).joint()
                        .velocity_start() for i in plant.GetJointActuatorIndices(robot)]
        self._state_port = self.DeclareVectorInputPort("robot_state",
                                                       plant.num_multibody_states())
        self._scratch = declare_scratch_plant_context(self, plant)
        self.DeclareVectorOutputPort("actuation", BasicVector(nu), self._calc,
                                     {self.input_port_ticket(self._state_port.get_index())})

    def _calc(self, context, output) -> None:
        plant_context = scratch_context(self._scratch, context)
        self._plant.SetPositionsAndVelocities(plant_context,
                                              self._state_port.Eval(context))
        tau_g = self._plant.CalcGravityGeneralizedForces(plant_context)
        output.SetFromVector(-tau_g[self._v_rows])
