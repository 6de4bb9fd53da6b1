"""Foundation: models, frames, PD holding and droop, determinism, what the head sees."""

from __future__ import annotations

import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.analysis import Simulator

from diagram.build import build_diagram
from diagram.cameras import camera_poses_in_head, render_cameras
from diagram.config import RIGHT_ARM_JOINTS
from diagram.scene import NAMED_FRAMES
from diagram.systems.gravity_feedforward import GravityFeedForward
from models import MODELS_DIR
from tests.conftest import bare_config

pytestmark = pytest.mark.timeout(240)


def _arm_angles(built, context) -> np.ndarray:
    pc = built.plant.GetMyContextFromRoot(context)
    return np.array([built.plant.GetJointByName(n).get_angle(pc) for n in RIGHT_ARM_JOINTS])


def test_models_parse_on_their_own():
    for name in ("robot.sdf", "vehicle.sdf"):
        plant = MultibodyPlant(0.0)
        models = Parser(plant).AddModels(str(MODELS_DIR / name))
        assert len(models) == 1
        plant.Finalize()
        assert plant.num_bodies() > 1


def test_package_data_covers_the_models_and_the_page():
    """Every non-Python file under models/ and diagram/web/ is shipped by pyproject.toml's
    package-data (a wheel has nothing else)."""
    tomllib = pytest.importorskip("tomllib")      # Python >= 3.11
    root = Path(__file__).resolve().parent.parent
    data = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"][
        "package-data"]
    for package, folder in (("models", root / "models"), ("diagram", root / "diagram" / "web")):
        files = {f for f in folder.rglob("*") if f.is_file() and f.suffix not in (".py", ".pyc")}
        shipped = {f for pattern in data[package] for f in (root / package).glob(pattern)}
        assert files, folder
        assert files <= shipped, sorted(str(f) for f in files - shipped)


def test_building_the_scene_does_not_import_the_model_generator():
    code = ("import sys; from diagram.build import build_diagram; from tests.conftest import "
            "bare_config; build_diagram(bare_config()); "
            "assert 'models.make_models' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True,
                   cwd=Path(__file__).resolve().parent.parent)


def test_meshcat_listens_on_127_0_0_1_at_the_configured_port():
    with socket.socket() as probe:                  # a port that was free a moment ago
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    config = bare_config().with_overrides(meshcat={"enabled": True, "port": port})
    built = build_diagram(config)
    assert built.meshcat.port() == port
    assert built.meshcat.web_url() == f"http://127.0.0.1:{port}"


def test_every_named_frame_exists_and_cameras_are_a_multisense_baseline_apart(bare):
    built = build_diagram(bare)
    for frame in NAMED_FRAMES.values():
        assert built.plant.HasFrameNamed(frame), frame
    X_HL, X_HR = camera_poses_in_head(built.plant)
    p_LR_L = (X_HL.inverse() @ X_HR).translation()
    # The right camera sits 0.07 m along the left optical frame's +x (right).
    np.testing.assert_allclose(p_LR_L, [0.07, 0.0, 0.0], atol=1e-9)
    # Optical frame convention: +z forward (head +x), +y down (head -z).
    R = X_HL.rotation().matrix()
    np.testing.assert_allclose(R[:, 2], [1, 0, 0], atol=1e-9)
    np.testing.assert_allclose(R[:, 1], [0, 0, -1], atol=1e-9)


def test_right_arm_has_six_revolute_joints_with_limits(bare):
    built = build_diagram(bare)
    for name in RIGHT_ARM_JOINTS:
        joint = built.plant.GetJointByName(name)
        assert joint.num_positions() == 1
        assert joint.position_lower_limits()[0] < joint.position_upper_limits()[0]
        assert np.isfinite(joint.position_lower_limits()[0])
    mass = sum(built.plant.GetBodyByName(b).default_mass()
               for b in ("r_clav", "r_scap", "r_uarm", "r_larm", "r_wrist", "r_hand_link"))
    assert 4.0 < mass < 15.0


def _hold_error_deg(gravity_feedforward: bool) -> np.ndarray:
    cfg = bare_config(plant={"gravity_feedforward": gravity_feedforward})
    built = build_diagram(cfg)
    context = built.create_context()
    q_cmd = _arm_angles(built, context)
    sim = Simulator(built.diagram, context)
    sim.AdvanceTo(2.0)
    return np.degrees(np.abs(_arm_angles(built, context) - q_cmd))


def test_gravity_feedforward_is_minus_the_gravity_torque_of_each_actuated_joint(bare):
    built = build_diagram(bare)
    plant, robot = built.plant, built.scene.robot
    gff = GravityFeedForward(plant=plant, robot=robot)
    gff_context = gff.CreateDefaultContext()
    plant_context = plant.CreateDefaultContext()
    rng = np.random.default_rng(7)
    actuated = [plant.get_joint_actuator(i).joint() for i in plant.GetJointActuatorIndices(robot)]
    for _ in range(5):
        q = rng.uniform(plant.GetPositionLowerLimits(), plant.GetPositionUpperLimits())
        v = rng.normal(size=plant.num_velocities())
        plant.SetPositionsAndVelocities(plant_context, np.concatenate([q, v]))
        tau_g = plant.CalcGravityGeneralizedForces(plant_context)
        gff.get_input_port(0).FixValue(gff_context, np.concatenate([q, v]))
        expected = [-tau_g[joint.velocity_start()] for joint in actuated]
        np.testing.assert_allclose(gff.get_output_port(0).Eval(gff_context), expected,
                                   rtol=0, atol=1e-9)


def test_arm_holds_commanded_pose_with_gravity_feedforward():
    err = _hold_error_deg(True)
    print("hold error with feed-forward (deg):", err)
    assert err.max() < 0.001


def test_arm_droops_measurably_without_gravity_feedforward():
    err = _hold_error_deg(False)
    print("droop without feed-forward (deg):", np.round(err, 3))
    assert err.max() > 0.5


def test_five_seconds_twice_give_identical_states(bare):
    finals = []
    for _ in range(2):
        built = build_diagram(bare)
        context = built.create_context()
        Simulator(built.diagram, context).AdvanceTo(5.0)
        finals.append(built.plant.GetMyContextFromRoot(context).get_discrete_state_vector()
                      .CopyToVector())
    np.testing.assert_array_equal(finals[0], finals[1])


def test_left_camera_sees_the_steering_wheel_and_the_shifter_handle(bare):
    built = build_diagram(bare)
    context = built.create_context()
    sg = built.render_scene_graph
    query = sg.get_query_output_port().Eval(sg.GetMyContextFromRoot(context))
    color_camera, _ = render_cameras(bare.stereo)
    head = built.scene.render.frame_id(built.plant.GetBodyByName("head").index())
    X_HL, _ = camera_poses_in_head(built.plant)
    labels = np.array(query.RenderLabelImage(color_camera, head, X_HL).data)[:, :, 0]
    total = labels.size
    for body in ("steering_wheel", "shifter"):
        label = int(built.plant.GetBodyByName(body).index())   # Drake labels by body index
        fraction = np.count_nonzero(labels == label) / total
        print(f"{body}: {fraction:.1%} of the left image")
        assert fraction > 0.002, body
