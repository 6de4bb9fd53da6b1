"""Every tunable of pickreach, in one dataclass tree, with the defaults users get.

Build a variant with ``dataclasses.replace`` or ``Config.with_overrides``; nothing else in the
package holds a default of its own.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from models.geometry import FINGER_CLOSED, FINGER_OPEN

RIGHT_ARM_JOINTS = ("r_arm_shy", "r_arm_shx", "r_arm_shz", "r_arm_ely", "r_arm_wrz", "r_arm_wry")
WAIST_JOINTS = ("back_bkz", "back_bky")
NECK_JOINTS = ("neck_ry",)
# Constants with one meaning, read wherever they are needed (the fields below that default to
# them keep the tunable in the tree).
# A click's image stamp matches a kept cloud's capture stamp within this (s): far below any
# stereo period, far above the rounding of a stamp that went through JSON or a text field.
STAMP_TOLERANCE = 1e-3
STANDOFF = 0.08         # m, pre-grasp: the palm this far out along the normal (ReachConfig)
BLOCK_SIZE = 5          # px, SGBM's matching window (StereoConfig); the pick's correlation unit


@dataclass(frozen=True)
class PlantConfig:
    time_step: float = 0.002            # s, discrete MultibodyPlant step (SAP solver)
    contact_model: str = "point"        # "point" (cheapest) or "hydroelastic_with_fallback"
    gravity_feedforward: bool = False   # add gravity torques to the PD actuation (no droop)


@dataclass(frozen=True)
class PoseConfig:
    """The seated start pose: neck pitched down at the controls (the 2013 notes' one_shot_move)."""

    joints: dict = field(default_factory=lambda: {
        "back_bkz": 0.0, "back_bky": 0.0, "neck_ry": 0.85,
        "r_arm_shy": -0.35, "r_arm_shx": -0.15, "r_arm_shz": 0.0,
        "r_arm_ely": -1.70, "r_arm_wrz": 0.0, "r_arm_wry": 0.0,
        "r_finger_a": FINGER_OPEN, "r_finger_b": FINGER_OPEN,
    })


@dataclass(frozen=True)
class GainsConfig:
    """MultibodyPlant's built-in joint PD gains (N·m/rad, N·m·s/rad)."""

    kp: dict = field(default_factory=lambda: {
        "back_bkz": 3000.0, "back_bky": 3000.0, "neck_ry": 300.0,
        "r_arm_shy": 400.0, "r_arm_shx": 400.0, "r_arm_shz": 150.0,
        "r_arm_ely": 250.0, "r_arm_wrz": 40.0, "r_arm_wry": 40.0,
        "r_finger_a": 4.0,
    })
    # About critical damping for the reflected inertias at the start pose.
    kd: dict = field(default_factory=lambda: {
        "back_bkz": 150.0, "back_bky": 150.0, "neck_ry": 8.0,
        "r_arm_shy": 27.0, "r_arm_shx": 27.0, "r_arm_shz": 5.5,
        "r_arm_ely": 9.0, "r_arm_wrz": 1.3, "r_arm_wry": 1.3,
        "r_finger_a": 0.03,
    })


@dataclass(frozen=True)
class NeckScanConfig:
    enabled: bool = False               # sweep the neck so that the cameras move
    amplitude: float = 0.15             # rad, around the start pose
    period: float = 8.0                 # s for one sweep there and back


@dataclass(frozen=True)
class StereoConfig:
    width: int = 1024                   # px per camera (MultiSense SL: 1024x544 at 10 Hz)
    height: int = 544
    horizontal_fov_deg: float = 80.0    # deg; square pixels, principal point at the centre
    baseline: float = 0.07              # m between the optical centres (MultiSense SL)
    rate_hz: float = 10.0               # stereo frames per simulated second
    near: float = 0.15                  # m, render clipping
    far: float = 8.0
    num_disparities: int = 112          # SGBM search range, a positive multiple of 16
    min_disparity: int = 16             # px; 16..128 px covers 0.33-2.7 m at f=610, B=0.07
                                        # (1024x544; the cabin's views need 29-132 px, the
                                        # nearest 1% is the robot's own shoulder), 0.21-1.7 m
                                        # at 640x360
    block_size: int = BLOCK_SIZE        # SGBM matching window (odd)
    mode: str = "sgbm3way"              # "sgbm", "sgbm3way", "hh" (OpenCV StereoSGBM modes)
    uniqueness_ratio: int = 15          # % margin the best match must win by
    speckle_window: int = 100           # px, speckle regions smaller than this are removed
    speckle_range: int = 2              # disparity levels within one speckle region
    lr_max_diff: float = 1.0            # px, left-right consistency check
    texture_threshold: float = 2.0      # min local intensity std-dev for a pixel to be matched
    refine_iterations: int = 1          # Gauss-Newton sub-pixel steps after SGBM (0 = none)
    coarse_to_fine: bool = False        # SGBM on the half-resolution pair, refined at full
                                        # resolution (match_stereo; bench_stereo table 4)
    noise_std: float = 1.5              # grey levels of Gaussian image noise (0 = clean)
    disparity_sigma: float = 0.25       # px, the matcher's sub-pixel error, used for σz
    seed: int = 0                       # noise seed (per frame: seed + frame index)
    renderer: str = "vtk"               # "vtk" (RenderEngineVtk, headless) or "gl"
                                        # (RenderEngineGl: needs an X display, e.g. Xvfb)
    still_tolerance: float = 2e-5       # m (and rotation-matrix entries): no body nor camera
                                        # moved more since the last render -> reuse that pair
                                        # with fresh noise (0.01 px at 1 m; -1 = always render)
    poll_period: float = 0.01           # s, real-time mode: how often a finished match is
                                        # looked for (published at once, not a period later)
    queue: int = 0                      # real-time mode: captures that may wait while one is
                                        # matched (0: drop while the matcher is busy; 1: one
                                        # waits, so the matcher never idles)
    capture_when_free: bool = True      # real-time mode: a period tick dropped because the
                                        # matcher was busy is made up at the first poll tick
                                        # the matcher is free (a triggered camera: the stamp
                                        # is that tick), not at the next period tick
    min_rate_hz: float = 2.0            # real-time mode: a late capture is still made when
                                        # the last one is 1/min_rate_hz old (the operator's
                                        # view never freezes; 0 = drop every late capture)


@dataclass(frozen=True)
class SelectorConfig:
    window_radius: int = 10             # px, half-size of the window around the click
    min_support: int = 8                # valid points needed to accept a pick
    depth_gate: float = 0.03            # m, keep points this close to the clicked surface
    color_gate: float | None = None     # RGB distance gate (None: depth only)
    mad_k: float = 3.0                  # outlier rejection at k robust sigmas
    history: float = 5.0                # s of clouds kept, so that an old image still resolves
    period: float = 0.02                # s, how often the click queue is drained


@dataclass(frozen=True)
class TransformConfig:
    period: float = 0.01                # s, recording period (100 Hz)
    cache_duration: float = 10.0        # s of history kept (tf's default)


@dataclass(frozen=True)
class ReachConfig:
    joints: tuple = RIGHT_ARM_JOINTS    # the joint mask: only these joints move
    period: float = 0.1                 # s, one Jacobian-transpose step (the 2013 notes: 10 Hz)
    goal_check_period: float = 0.02     # s, how often a new goal is looked for between steps
    gain: float | None = None           # α of dq = α·Jᵀ·dp (rad/m²); None: Buss's adaptive α
    max_step: float = 0.10              # rad, max |dq| per step (the 2013 notes: 0.05; the
                                        # wrist turns up to 1.7 rad to face a surface)
    move_duration: float = 0.1          # s, smooth move from one command to the next (<= period)
    mode: str = "commanded"             # "commanded" (integral, as in 2013) or "actual" (gentle)
    anti_windup: bool = True            # bound command lead and pause without progress
    max_lead: float = 0.12              # rad, command may lead the measured angle by this much
    progress_eps: float = 0.002         # m per step: less progress while pinned at max_lead
                                        # for 3 steps ends the goal "blocked"
    stall_time: float = 1.5             # s; a hand error that falls by less than
    stall_progress: float = 0.005       # m in stall_time ends the goal "blocked" (bounded time)
    arrive_tolerance: float = 0.01      # m, "arrived" when the hand error is below this
    # Approach (docs/architecture.md): "normal" meets the surface palm first along the pick's
    # normal, "ray" along the camera ray, "none" drives r_hand onto the point, position only,
    # as the 2013 notes did (and filters hand-control collisions so that it can get there).
    approach: str = "normal"
    standoff: float = STANDOFF          # m, pre-grasp: the palm this far out along the normal
    rotation_weight: float = 0.15       # m per rad: e = [w·θ, position error]
    iterations: int = 4                 # Jᵀ iterations on the model per step (approach modes;
                                        # "none" takes one, as in 2013)
    approach_cone_deg: float = 15.0     # deg, palm axis vs -normal accepted where exact
                                        # alignment is out of reach
    pregrasp_tolerance: float = 0.01    # m, pre-grasp reached within this (and the cone)
    approach_rotation_share: float = 0.7  # of rotation_weight while moving in: the palm keeps
                                        # its pre-grasp axis loosely, trading a few degrees
                                        # (within the cone) for reach
    approach_speed: float = 0.05        # m/s, the approach sub-goal's speed along -normal
    approach_lead: float = 0.012        # m, the sub-goal runs at most this far ahead of the palm
    contact_lead: float = 0.03          # rad, max_lead while approaching and in contact: the
                                        # press stays gentle
    overtravel: float = 0.03            # m beyond the picked point without contact: blocked
    contact_force: float = 2.0          # N on the hand: contact
    press_depth: float = 0.002          # m, the holding sub-goal lies this far into the surface
    hold_settle: float = 0.3            # s in contact before "holding"
    # Collision avoidance in the same Jᵀ step (docs/architecture.md): for arm bodies closer
    # than influence_distance to the cabin or the robot's other bodies, a velocity damper
    # (no closest point closes in faster than damper_rate of its distance beyond
    # safety_distance + damper_margin per step) and Khatib's push (repulsion_gain m at
    # safety_distance, 4x inside it). The push is off (gain 0) by default: measured in
    # benchmarks/bench_collision.py, even 0.005 m balances the task near the rim and the
    # palm stalls short of its pre-grasp; the damper alone reaches them, clear of the rim.
    repulsion: bool = True
    # Plan before execute (diagram/systems/feasibility.py): each new goal is checked by
    # InverseKinematics for a collision-free pre-grasp (safety_distance from every body, the
    # approach cone) and rejected before moving if there is none; with plan_posture the arm
    # first moves in joint space to that posture, then Jacobian transpose takes over.
    feasibility_check: bool = True
    plan_posture: bool = False
    # Real-time mode only: run the check in a process of its own (FeasibilityWorker), so that
    # the simulation never waits for InverseKinematics. Off by default: measured on this
    # 2-core machine with the page open (bench_realtime), the check then takes 390-815 ms of
    # wall time against 30-150 ms on the simulation thread, as it shares the saturated cores.
    check_in_worker: bool = False
    influence_distance: float = 0.06    # m
    safety_distance: float = 0.01       # m
    repulsion_gain: float = 0.0         # m of push per step at safety_distance
    damper_rate: float = 0.5            # per step, a near body may close at most this share of
                                        # its distance beyond safety_distance (the damper)
    damper_margin: float = 0.003        # m: the damper aims this far beyond safety_distance
    # "qp": the Jᵀ step changed by the least amount that keeps every damper constraint, the
    # joint limits and the step bound exactly (diagram/reach/damper.py, a MathematicalProgram);
    # "sweeps": three projection sweeps over the pairs, which only approximate them. Sweeps
    # by default: behind the rim, high, at 5 mm safety (tests/test_collision.py) the QP's
    # exact constraints slowed the way in (pre-grasp at 8.8 s against 6.4 s, no contact in
    # 11 s); see bench_collision's "QP damper" variant.
    damper: str = "sweeps"
    damper_solver: str = "clarabel"     # "clarabel" or "osqp"
    damper_watch: float = 0.12          # m: the QP's rows cover pairs this near (beyond
                                        # influence_distance they only bound a step's approach)
    # The contact-force guard (diagram/reach/force_guard.py), in every phase: one arm contact
    # with anything outside the robot over force_guard N and the command becomes the measured
    # arm plus its droop (no press) backed off force_backoff m along the contact normal, at
    # each step (and at every goal check in the approach); over force_soft N a step may not
    # press it
    # further. 0 turns the guard off. Under issue 22's bound of 30 N per contact.
    force_guard: float = 24.0           # N
    force_soft: float = 15.0            # N
    force_backoff: float = 0.003        # m
    # A way out of local minima (diagram/systems/path_planner.py): when the Jᵀ step stalls on
    # the way to the pre-grasp (no progress for stall_time, or pinned), RRT-Connect plans a
    # joint-space path to the feasibility check's posture, every arm body path_clearance from
    # everything; the arm follows it (the damper only measuring), then goes on with Jᵀ. Once per
    # goal.
    path_planning: bool = True
    path_clearance: float = 0.015       # m (above safety_distance + damper_margin, so the
                                        # damper lets the arm follow the path)
    path_max_checks: int = 6000         # collision checks per plan (about 0.1 ms each here)


@dataclass(frozen=True)
class HandConfig:
    """The two-finger hand (models/geometry.py): one actuated joint, the other coupled to it."""

    joint: str = "r_finger_a"           # the actuated finger joint
    follower: str = "r_finger_b"        # coupled to it (same angle)
    period: float = 0.01                # s, the hand controller's update
    open_angle: float = FINGER_OPEN     # rad, swept back along the hand's sides
    closed_angle: float = FINGER_CLOSED  # rad, fully closed (on nothing)
    closing_speed: float = 4.0          # rad/s of the closing command
    opening_speed: float = 8.0          # rad/s of the opening command (a step to open_angle
                                        # swung the fingers at 140 rad/s: the hand's reaction
                                        # knocked the palm on the shifter's ball, 23 N)
    touch_force: float = 0.5            # N between a finger and the object: that side touches
    squeeze: float = 0.15               # rad the command leads the fingers once both touch
                                        # (about 13 N per finger at the default gain)
    settle: float = 0.2                 # s both sides in contact before "grasped"
    open_tolerance: float = 0.15        # rad from open_angle: the hand is open


@dataclass(frozen=True)
class GraspConfig:
    """Grasp in context (docs/architecture.md): shape fits seeded by clicks, and the grasp
    poses derived from them."""

    pool_window: float = 4.0            # s: wheel-mode clicks this close to the first pool
    max_seeds: int = 3                  # ... at most this many
    roi_margin: float = 0.03            # m beyond the shape's size around the seeds
    pixel_stride: int = 2               # use every n-th pixel of the region of interest
    normal_radius: int = 3              # px, half-step of the finite differences for normals
    ransac_iterations: int = 200
    inlier_distance: float = 0.004      # m from the surface: an inlier
    seed_distance: float = 0.012        # m: the fitted surface must pass this close to a seed
    min_inliers: int = 150              # points on the fitted shape needed to accept it
    max_residual: float = 0.004         # m, RMS distance of the inliers after refinement
    radius_tolerance: float = 0.12      # relative: a free-radius fit must agree this well
    max_clutter: float = 0.5            # points 6-25 mm off the fitted surface per inlier
                                        # (a rim: 0.06; a torus fitted into a plane: 1.3-1.8)
    seed: int = 0                       # RANSAC's random seed (deterministic)
    handle_from: str = "above"          # "above" or "driver": the ball's approach direction


@dataclass(frozen=True)
class MeshcatConfig:
    enabled: bool = True                # start Meshcat (tests turn it off)
    port: int | None = None             # None: Drake picks (7000 or the next free)
    host: str = "127.0.0.1"             # where Meshcat listens (hmi_reach's --host moves it
                                        # with the pick page, with the same warning)
    publish_period: float = 0.1         # s, the robot (Drake's MeshcatVisualizer) and the
                                        # markers: some 25 messages a draw, each one a cost in
                                        # every viewer (the page's 3-D view draws twice a
                                        # simulated second: docs/architecture.md, The page's share)
    cloud_period: float = 0.1           # s, stereo cloud visualisation
    cloud_stride: int = 2               # draw every n-th pixel of the cloud, at least ...
    cloud_max_points: int = 30_000      # ... and a larger stride where that would draw more
                                        # pixels (640x360: every 3rd, 1024x544: every 5th,
                                        # 2048x1088: every 9th; 24 bytes a point to each viewer)
    cloud_path: str = "/drake/stereo_cloud"


@dataclass(frozen=True)
class ServerConfig:
    host: str = "127.0.0.1"
    port: int = 7001
    click_timeout: float = 2.0          # s an HTTP click waits for the simulation's answer
    max_connections: int = 64           # HTTP connections open at once (more: 503), and as many
                                        # WebSocket viewers (Tornado has no bound of its own)
    header_timeout: float = 5.0         # s for a request's headers, also an idle keep-alive
                                        # connection's wait (Tornado's idle_connection_timeout)
    body_timeout: float = 5.0           # s for a request's body (Tornado's body_timeout)
    linger_after_error: float = 5.0     # s the page is still served after the simulation died,
                                        # so that an open page can say why (then exit 1)


@dataclass(frozen=True)
class RealtimeConfig:
    """Real-time mode (hmi_reach; docs/architecture.md, Threads): the simulation is paced to the
    wall clock and the stereo system drops captures instead of slowing it down."""

    rate: float = 1.0                   # simulated seconds per wall second
    max_lag: float = 0.05               # s behind the wall clock: the next capture is dropped
    slip_lag: float = 0.5               # s behind: that time is given up (the pace restarts
                                        # from now), so the world never fast-forwards to catch up
    gate_period: float = 0.01           # s, how often FrameGate reads the wall clock


@dataclass(frozen=True)
class LcmConfig:
    """LCM (issue 23): picks, goals, status, the stereo cloud and the scene published for other
    processes, and, opt-in, clicks, commands and goals taken from them (docs/architecture.md,
    LCM). Off unless asked (examples: --lcm)."""

    enabled: bool = False               # add the LCM systems to the diagram
    # ttl=0: multicast that stays on this machine; a ttl above 0 reaches other machines.
    url: str = "udpm://239.255.76.67:7667?ttl=0"
    commands: bool = False              # listen to the click, command and goal-in channels:
                                        # any process that can reach the URL moves the arm
    pick_channel: str = "PICKREACH_PICK"          # out: every selector outcome, once, in order
    goal_channel: str = "PICKREACH_GOAL"          # out: the approach target in pelvis
    status_channel: str = "PICKREACH_STATUS"      # out: reach phase, refusals, LCM counters
    click_channel: str = "PICKREACH_CLICK"        # in: a pixel, its image stamp, the mode
    command_channel: str = "PICKREACH_COMMAND"    # in: stop, undo, open, close
    goal_in_channel: str = "PICKREACH_GOAL_IN"    # in: a point and normal in a named frame
    cloud_channel: str = "DRAKE_POINT_CLOUD_STEREO"  # out: the stereo cloud in world (meldis)
    pick_period: float = 0.02           # s, how often new picks are published (the
                                        # selector's period: each one period after it)
    status_period: float = 0.1          # s, PICKREACH_GOAL and PICKREACH_STATUS
    cloud_period: float = 0.2           # s, the stereo cloud (0: not published)
    cloud_max_points: int = 20_000      # point budget: every n-th pixel in both directions,
                                        # the smallest n that keeps the grid within it
    viewer_period: float = 0.05         # s, DrakeVisualizer's DRAKE_VIEWER_DRAW (0: none)
    poll_period: float = 0.02           # s, how often the input counters enter the Context
    max_queued: int = 32                # LCM clicks waiting in the click queue at most; more
                                        # are dropped and counted (a flood cannot push the
                                        # page's clicks out of the queue)


@dataclass(frozen=True)
class RecordingConfig:
    """Recordings (issue 26; diagram/systems/recorder.py): the run's channels as an MCAP file
    that Foxglove opens, and/or live over the Foxglove SDK's WebSocket server. Off unless asked
    (examples: --record-mcap FILE.mcap, --foxglove; scripted_reach --report writes run.mcap)."""

    path: str | None = None             # write the MCAP file here (None: no file)
    live: bool = False                  # serve the same channels to Foxglove over WebSocket
    host: str = "127.0.0.1"             # where the live server listens (this machine only; any
                                        # other address prints a warning)
    port: int = 8765                    # the live server's port (Foxglove's default; 0: any)
    image_format: str = "jpeg"          # /stereo/left and /stereo/cloud_image: "jpeg" or "png"
                                        # (lossless: 7.7x the bytes, bench_recording)
    jpeg_quality: int = 90
    cloud_max_points: int = 20_000      # /stereo/points budget: every n-th pixel in both
                                        # directions, the smallest n that keeps the grid within
                                        # it (1024x544: every 6th)
    disparity: bool = True              # /stereo/disparity: the whole disparity map, lossless
                                        # (examples.repick picks in it to the bit); most of a
                                        # recording's bytes
    tf_rate: float = 20.0               # Hz, /tf (the transform store's named frames)
    poll_period: float = 0.01           # s, how often a new stereo frame and new picks are
                                        # looked for (stereo.poll_period)
    status_period: float = 0.1          # s, /goal, /reach/status, /hand/status, /contact and
                                        # /scene (the reach's rate)
    compression: str = "zstd"           # MCAP chunk compression: "zstd", "lz4" or "none"


@dataclass(frozen=True)
class Config:
    plant: PlantConfig = field(default_factory=PlantConfig)
    pose: PoseConfig = field(default_factory=PoseConfig)
    gains: GainsConfig = field(default_factory=GainsConfig)
    neck_scan: NeckScanConfig = field(default_factory=NeckScanConfig)
    stereo: StereoConfig = field(default_factory=StereoConfig)
    selector: SelectorConfig = field(default_factory=SelectorConfig)
    transforms: TransformConfig = field(default_factory=TransformConfig)
    reach: ReachConfig = field(default_factory=ReachConfig)
    hand: HandConfig = field(default_factory=HandConfig)
    grasp: GraspConfig = field(default_factory=GraspConfig)
    meshcat: MeshcatConfig = field(default_factory=MeshcatConfig)
    server: ServerConfig = field(default_factory=ServerConfig)
    realtime: RealtimeConfig = field(default_factory=RealtimeConfig)
    lcm: LcmConfig = field(default_factory=LcmConfig)
    recording: RecordingConfig = field(default_factory=RecordingConfig)
    # Which parts build_diagram adds (tests build smaller diagrams).
    with_stereo: bool = True
    with_selector: bool = True
    with_reach: bool = True

    def with_overrides(self, **sections) -> Config:
        """``cfg.with_overrides(stereo={"width": 640}, plant={"gravity_feedforward": True})``."""
        updates = {}
        for name, values in sections.items():
            current = getattr(self, name)
            if dataclasses.is_dataclass(current):
                updates[name] = dataclasses.replace(current, **values)
            else:
                updates[name] = values
        return dataclasses.replace(self, **updates)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @staticmethod
    def from_file(path) -> Config:
        """The Config a YAML (or JSON) file describes: a mapping of sections to the fields that
        differ from the defaults, or a whole ``to_dict()``, or a scripted_reach report (its
        ``run.config``), so that a reported run can be reproduced. Unknown sections or fields
        raise ValueError naming them and the allowed ones."""
        from pydrake.common.yaml import yaml_load_file

        data = yaml_load_file(str(path))
        if isinstance(data, dict) and isinstance(data.get("run"), dict) and \
                "config" in data["run"]:
            data = data["run"]["config"]
        if not isinstance(data, dict):
            raise ValueError(f"{path}: expected a mapping of config sections, got "
                             f"{type(data).__name__}")
        base = Config()
        names = {f.name for f in dataclasses.fields(base)}
        sections = {}
        for name, values in data.items():
            if name not in names:
                raise ValueError(f"{path}: unknown config section {name!r}; allowed: "
                                 f"{', '.join(sorted(names))}")
            current = getattr(base, name)
            if not dataclasses.is_dataclass(current):
                sections[name] = values
                continue
            fields = {f.name: f for f in dataclasses.fields(current)}
            if not isinstance(values, dict):
                raise ValueError(f"{path}: section {name!r} must be a mapping of its fields")
            unknown = sorted(set(values) - set(fields))
            if unknown:
                raise ValueError(f"{path}: unknown field {name}.{unknown[0]}; allowed: "
                                 f"{', '.join(sorted(fields))}")
            sections[name] = {k: _as_field_type(getattr(current, k), v, f"{path}: {name}.{k}")
                              for k, v in values.items()}
        return base.with_overrides(**sections)


def _as_field_type(default, value, where: str):
    """A value read from YAML in the type of the field's default: a tuple for a tuple, a float
    for a float (YAML 1.1 reads a JSON number like 2e-05, without a dot, as a string)."""
    if isinstance(default, tuple) and isinstance(value, list):
        return tuple(value)
    if isinstance(default, float) and isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            raise ValueError(f"{where} must be a number, got {value!r}") from None
    return value
