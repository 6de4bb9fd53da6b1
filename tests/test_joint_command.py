"""JointCommand (Drake primitives) gives JointCommandMux's (one Python leaf) desired state."""

from __future__ import annotations

import numpy as np
import pytest
from pydrake.systems.framework import DiagramBuilder

from diagram.config import Config, NeckScanConfig
from diagram.scene import add_scene, start_positions
from diagram.systems.joint_command import JointCommand, JointCommandMux

pytestmark = pytest.mark.timeout(60)


@pytest.mark.parametrize("scan", [False, True])
@pytest.mark.parametrize("with_arm_and_hand", [False, True])
def test_the_primitives_give_the_python_mux_s_desired_state(scan, with_arm_and_hand):
    cfg = Config()
    scene = add_scene(DiagramBuilder(), cfg)
    names, q0 = scene.actuated_joints, start_positions(scene, cfg)
    kw = {"joint_names": names, "q_start": q0,
          "arm_joints": cfg.reach.joints if with_arm_and_hand else (),
          "hand_joints": (cfg.hand.joint,) if with_arm_and_hand else (),
          "neck_scan": NeckScanConfig(enabled=scan)}
    leaf, primitives = JointCommandMux(**kw), JointCommand(**kw)
    rng = np.random.default_rng(0)
    arm = rng.normal(size=2 * len(cfg.reach.joints))
    hand = rng.normal(size=2)
    contexts = []
    for system in (leaf, primitives):
        context = system.CreateDefaultContext()
        if with_arm_and_hand:
            system.arm_desired_state_input_port().FixValue(context, arm)
            system.hand_desired_state_input_port().FixValue(context, hand)
        contexts.append(context)
    for t in (0.0, 0.37, 1.9, 5.25):
        values = []
        for system, context in zip((leaf, primitives), contexts, strict=True):
            context.SetTime(t)
            values.append(system.desired_state_output_port().Eval(context).copy())
        np.testing.assert_allclose(values[1], values[0], rtol=0, atol=1e-12)
        assert primitives.neck_angle(t) == leaf.neck_angle(t)
    if with_arm_and_hand:
        assert np.abs(values[1] - np.concatenate([q0, np.zeros(len(q0))])).max() > 0.1
