"""The reach rig shared by bench_reach and tests/test_jacobian_transpose.py: the robot in the
cabin with the transform store and the JacobianTransposeIntegrator (diagram/reach/), the goal
fixed on the integrator's input, and the reach target set."""

from __future__ import annotations

import numpy as np
from pydrake.multibody.tree import BodyIndex
from pydrake.systems.analysis import Simulator

from diagram.build import build_diagram
from diagram.config import Config
from diagram.contact_forces import contacts_between
from diagram.reach.collision_terms import ARM_BODIES
from diagram.scene import add_scene, start_positions
from diagram.systems.joint_command import JointCommandMux
from diagram.types import ApproachTarget, Header, ReachStatus

# Reachable, collision-free targets in the cabin: offsets (m, pelvis frame) from the hand's
# start position, 0.10-0.39 m away, down towards the controls and back towards the body.
TARGET_OFFSETS = [
    (0.0, 0.0, -0.10), (0.0, 0.0, -0.20), (-0.10, 0.0, -0.25), (-0.15, 0.0, -0.10),
    (-0.10, -0.10, -0.20), (-0.20, 0.05, -0.20), (0.0, -0.10, -0.10), (-0.25, 0.0, -0.30),
    (0.05, -0.05, -0.10), (-0.10, -0.05, -0.30), (0.0, 0.05, -0.25), (-0.20, -0.10, -0.10),
]


def add_scene_with_command(builder, config: Config):
    """The plant and scene graph of ``config`` and the JointCommandMux that feeds the plant's
    desired state (the start pose; the arm's command where an arm controller is connected),
    as build_diagram wires them: the Drake controllers of the benchmarks use the same plant."""
    scene = add_scene(builder, config)
    mux = builder.AddNamedSystem("joint_command", JointCommandMux(
        joint_names=scene.actuated_joints, q_start=start_positions(scene, config),
        arm_joints=config.reach.joints, neck_scan=config.neck_scan))
    builder.Connect(mux.desired_state_output_port(),
                    scene.plant.get_desired_state_input_port(scene.robot))
    return scene, mux


def reach_config(plant: dict | None = None, **reach) -> Config:
    """The robot in the cabin, the store and the integrator; no stereo, selector, Meshcat or
    page. ``plant`` and ``reach`` override those sections; the reach is position-only
    (approach "none", the 2013 notes' r_hand point) unless ``approach`` says otherwise, and
    the plain Jacobian-transpose reach (no plan-before-execute check, no collision terms)
    unless ``feasibility_check`` or ``repulsion`` say otherwise: the rig measures the Jᵀ core
    (the tests of its anti-windup press on obstacles on purpose)."""
    reach = {"approach": "none", "feasibility_check": False, "repulsion": False, **reach}
    return Config(with_stereo=False, with_selector=False).with_overrides(
        meshcat={"enabled": False}, plant=plant or {}, reach=reach)


class Rig:
    """The plant, the store and the integrator, with the goal fixed on the input port."""

    def __init__(self, plant: dict | None = None, wall_clock=None, **reach) -> None:
        """``wall_clock``: real-time mode's (build_diagram), e.g. for the feasibility worker;
        the rig does not pace the simulation to it."""
        self.built = build_diagram(reach_config(plant, **reach), wall_clock=wall_clock)
        self.context = self.built.create_context()
        self.sim = Simulator(self.built.diagram, self.context)
        self.reach = self.built.systems["reach"]
        self.rc = self.reach.GetMyContextFromRoot(self.context)
        self.pc = self.built.plant.GetMyContextFromRoot(self.context)
        self.sim.Initialize()
        self.seq = 0

    def status(self) -> ReachStatus:
        return self.reach.status_output_port().Eval(self.rc)

    def hand(self) -> np.ndarray:
        return np.array(self.status().hand_pelvis)

    def goal(self, p, frame: str = "pelvis", stamp: float | None = None,
             normal=(-1.0, 0.0, 0.0)) -> None:
        """A new goal at ``p`` in ``frame``; ``normal`` is the surface's (towards the robot)."""
        self.seq += 1
        t = self.context.get_time() if stamp is None else stamp
        self.reach.goal_input_port().FixValue(
            self.rc, ApproachTarget(Header(t, frame), np.asarray(p, float),
                                    np.asarray(normal, float), seq=self.seq))

    def angles(self, names) -> np.ndarray:
        plant = self.built.plant
        return np.array([plant.GetJointByName(n).get_angle(self.pc) for n in names])

    def contact_force(self, body: str = "dashboard") -> float:
        """Total contact force (N) between the right arm and ``body``."""
        plant = self.built.plant
        results = plant.get_contact_results_output_port().Eval(self.pc)
        other = int(plant.GetBodyByName(body).index())
        arm = [plant.GetBodyByName(n).index() for n in
               ("r_hand_link", "r_wrist", "r_larm", "r_uarm")]
        return sum(c.force for c in contacts_between(results, arm) if c.other == other)

    def arm_contacts(self) -> list[tuple[str, str, float, float]]:
        """(arm body, other body, penetration depth m, |force| N) of every contact between an
        arm body and a body that is not the robot's."""
        plant = self.built.plant
        results = plant.get_contact_results_output_port().Eval(self.pc)
        arm = [plant.GetBodyByName(n).index() for n in ARM_BODIES]
        return [(plant.get_body(BodyIndex(c.body)).name(),
                 plant.get_body(BodyIndex(c.other)).name(), c.depth, c.force)
                for c in contacts_between(results, arm,
                                          plant.GetBodyIndices(self.built.scene.robot))]
