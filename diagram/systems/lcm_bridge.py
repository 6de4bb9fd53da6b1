"""add_lcm: the diagram's LCM interface (issue 23), with Drake's own systems on one DrakeLcm.

Out: every selector outcome on ``pick_channel`` (PickPublisher), the reach's goal and status
(LcmPublisherSystem of ReachStatusToLcm's outputs), the stereo cloud in world
(LcmPublisherSystem of StereoCloudToLcm), the scene (DrakeVisualizer: DRAKE_VIEWER_*), so
that meldis in another process draws robot, cabin and cloud. In, with ``config.lcm.commands``:
clicks, commands and goals (LcmInbox) into the ClickQueue. LcmInterfaceSystem handles the
subscriptions every step.
"""

from __future__ import annotations

import re

from drake import lcmt_point_cloud
from pydrake.geometry import DrakeVisualizer, DrakeVisualizerParams, Role
from pydrake.lcm import DrakeLcm
from pydrake.systems.lcm import LcmInterfaceSystem, LcmPublisherSystem

from diagram.click_queue import ClickQueue
from diagram.config import Config, LcmConfig
from diagram.lcm.pickreach_lcm import goal_t, status_t
from diagram.systems.lcm_commands import LcmCommandReceiver, LcmInbox
from diagram.systems.lcm_publishers import PickPublisher, ReachStatusToLcm, StereoCloudToLcm


def lcm_ttl(url: str) -> int | None:
    """The multicast ttl a udpm:// URL asks for (LCM's default is 0), None for another
    provider."""
    if not url.startswith("udpm://"):
        return None
    match = re.search(r"[?&]ttl=(\d+)", url)
    return int(match.group(1)) if match else 0


def lcm_notices(config: LcmConfig) -> list[str]:
    """What a run with this config should tell its user at start-up (none when LCM is off)."""
    if not config.enabled:
        return []
    lines = [f"LCM on {config.url}: picks on {config.pick_channel}, goal and status on "
             f"{config.goal_channel} and {config.status_channel}, the cloud on "
             f"{config.cloud_channel}, the scene on DRAKE_VIEWER_* (python -m "
             f"pydrake.visualization.meldis draws them)"]
    ttl = lcm_ttl(config.url)
    if ttl is not None and ttl > 0:
        lines.append(f"WARNING: LCM ttl={ttl}: other machines on the network can hear the "
                     f"picks" + (" and send clicks, goals and commands that move the arm"
                                 if config.commands else ""))
    if config.commands:
        where = "this machine" if ttl == 0 else "the network that reaches " + config.url
        lines.append(f"LCM commands on ({config.click_channel}, {config.command_channel}, "
                     f"{config.goal_in_channel}): any process on {where} can now move the arm")
    return lines


def add_lcm(builder, config: Config, scene, systems: dict, *, click_queue: ClickQueue,
            lcm: DrakeLcm | None = None) -> DrakeLcm:
    """Adds and wires the LCM systems (named ``lcm.*`` in ``systems``) to what ``systems``
    holds; returns the DrakeLcm (``lcm``, or a new one on config.lcm.url)."""
    cfg = config.lcm
    if lcm is None:
        lcm = DrakeLcm(cfg.url)
    systems["lcm.interface"] = builder.AddNamedSystem("lcm.interface", LcmInterfaceSystem(lcm))
    selector, reach, stereo = (systems.get(n) for n in ("selector", "reach", "stereo"))

    if selector is not None:
        picks = builder.AddNamedSystem("lcm.picks", PickPublisher(
            lcm=lcm, channel=cfg.pick_channel, period=cfg.pick_period))
        builder.Connect(selector.status_output_port(), picks.selector_status_input_port())
        systems["lcm.picks"] = picks

    receiver = None
    if cfg.commands:
        inbox = LcmInbox(lcm=lcm, click_queue=click_queue, max_queued=cfg.max_queued,
                         channels={cfg.click_channel: "click", cfg.command_channel: "command",
                                   cfg.goal_in_channel: "goal"})
        receiver = builder.AddNamedSystem("lcm.commands", LcmCommandReceiver(
            inbox=inbox, period=cfg.poll_period))
        systems["lcm.commands"] = receiver

    if reach is not None:
        convert = builder.AddNamedSystem("lcm.reach_status", ReachStatusToLcm())
        builder.Connect(reach.status_output_port(), convert.reach_status_input_port())
        if selector is not None:
            builder.Connect(selector.status_output_port(), convert.selector_status_input_port())
        if "commands" in systems:
            builder.Connect(systems["commands"].operator_command_output_port(),
                            convert.operator_command_input_port())
        if receiver is not None:
            builder.Connect(receiver.stats_output_port(), convert.lcm_input_input_port())
        for name, channel, lcm_type, port in (
                ("goal", cfg.goal_channel, goal_t, convert.goal_output_port()),
                ("status", cfg.status_channel, status_t, convert.status_output_port())):
            pub = builder.AddNamedSystem(f"lcm.{name}_publisher", LcmPublisherSystem.Make(
                channel=channel, lcm_type=lcm_type, lcm=lcm, publish_period=cfg.status_period))
            builder.Connect(port, pub.get_input_port())
            systems[f"lcm.{name}_publisher"] = pub
        systems["lcm.reach_status"] = convert

    if stereo is not None and cfg.cloud_period > 0:
        cloud = builder.AddNamedSystem("lcm.cloud", StereoCloudToLcm(
            max_points=cfg.cloud_max_points))
        builder.Connect(stereo.point_cloud_output_port(), cloud.point_cloud_input_port())
        builder.Connect(stereo.camera_pose_output_port(), cloud.camera_pose_input_port())
        pub = builder.AddNamedSystem("lcm.cloud_publisher", LcmPublisherSystem.Make(
            channel=cfg.cloud_channel, lcm_type=lcmt_point_cloud, lcm=lcm,
            publish_period=cfg.cloud_period))
        builder.Connect(cloud.lcmt_point_cloud_output_port(), pub.get_input_port())
        systems["lcm.cloud"] = cloud
        systems["lcm.cloud_publisher"] = pub

    if cfg.viewer_period > 0:
        systems["lcm.viewer"] = DrakeVisualizer.AddToBuilder(
            builder, scene.scene_graph, lcm=lcm, params=DrakeVisualizerParams(
                publish_period=cfg.viewer_period, role=Role.kIllustration))
    return lcm
