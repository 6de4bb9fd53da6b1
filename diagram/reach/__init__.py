"""The reach: a Jacobian-transpose approach of the palm to a picked point, in focused parts.

- ``maths``: the pure maths (Jᵀ step, max-step scaling, smallest rotation, minimum jerk);
- ``sequencer``: the approach's phases as data and each transition's rule;
- ``intake`` and ``goal_intake``: a goal message taken into pelvis, checked, accepted or refused;
- ``kinematics``: the arm's joints, Jacobians, droop and the iterated pose step;
- ``collision_terms``: near pairs, Khatib's push and the velocity damper;
- ``stall``: pin and no-progress detection; ``paths``: joint-space ways followed;
- ``commands``: stop, undo, open; ``status``: the ReachStatus message;
- ``task_step``: one control step; ``integrator``: the system, JacobianTransposeIntegrator.
- ``planning_scene``: the one RobotDiagram and SceneGraphCollisionChecker (per process) of the
  feasibility check, the path planner and the worker.
"""
