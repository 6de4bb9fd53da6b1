"""What LCM costs the loop (issue 23), and how fast a click over LCM becomes the goal.

    python -m benchmarks.bench_lcm [--resolution 1024x544] [--seconds 3]

Table 1: the same deterministic run (the robot idle after one click, LCM at its defaults with
the cloud, over udpm ttl=0, nobody listening) without and with LCM, alternated, CPU seconds
of this process per simulated second (on a machine shared with other work the difference is
within the runs' spread). Table 2: each LCM part's own CPU, timed on a real Context with thread
time, times its rate: what publishing costs. Table 3: simulated time from
a click entering the click queue (the page's way) or published on PICKREACH_CLICK to the
reach taking the goal (ReachStatus.goal_time), and the wall time of that stretch.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from pydrake.lcm import DrakeLcm
from pydrake.systems.analysis import Simulator

from benchmarks.report import print_header, print_table, progress
from diagram.build import build_diagram
from diagram.cameras import camera_intrinsics, project_to_pixel
from diagram.config import Config
from diagram.ground_truth import visible_surface_point
from diagram.systems.lcm_messages import click_bytes, cloud_message, status_message
from diagram.types import Click

URL = "udpm://239.255.76.67:7669?ttl=0"      # not the default port: no one else hears it


def _config(width: int, height: int, lcm: bool, commands: bool = False) -> Config:
    return Config().with_overrides(meshcat={"enabled": False},
                                   stereo={"width": width, "height": height},
                                   lcm={"enabled": lcm, "url": URL, "commands": commands})


def _shifter_pixel(built, context) -> tuple[float, float]:
    plant = built.plant
    X_WC = plant.GetFrameByName("left_camera_optical_frame").CalcPoseInWorld(
        plant.GetMyContextFromRoot(context))
    u, v, _ = project_to_pixel(X_WC, visible_surface_point("shifter_handle", X_WC.translation()),
                               camera_intrinsics(built.config.stereo))
    return float(u), float(v)


def cpu_per_sim_second(width: int, height: int, lcm: bool, seconds: float) -> tuple[float, int]:
    """CPU s of this process per simulated s from 1 s on (a click at 0.5 s), and the
    simulator's steps."""
    probe = build_diagram(_config(width, height, False))
    u, v = _shifter_pixel(probe, probe.create_context())
    built = build_diagram(_config(width, height, lcm),
                          scheduled_clicks=[(0.5, Click(u, v, 0.4, "bench"))])
    sim = Simulator(built.diagram, built.create_context())
    sim.Initialize()
    sim.AdvanceTo(1.0)
    cpu0 = time.process_time()
    sim.AdvanceTo(1.0 + seconds)
    cpu = (time.process_time() - cpu0) / seconds
    built.close()
    return cpu, sim.get_num_steps_taken()


def _ms(fn, n: int = 50) -> float:
    """CPU ms of this thread per call of ``fn`` (thread time: other processes' load on the
    shared cores does not count)."""
    fn()
    t0 = time.thread_time()
    for _ in range(n):
        fn()
    return (time.thread_time() - t0) / n * 1000


def part_costs(width: int, height: int) -> list[tuple[str, float, float]]:
    """(part, CPU ms per event, events per simulated s) of each LCM piece at the defaults,
    timed on a real Context at 0.5 s (after a click): what the run without LCM does not do."""
    lcm_cfg = _config(width, height, True, commands=True)
    probe = build_diagram(_config(width, height, False))
    u, v = _shifter_pixel(probe, probe.create_context())
    lcm = DrakeLcm(URL)
    built = build_diagram(lcm_cfg, lcm=lcm, scheduled_clicks=[(0.3, Click(u, v, 0.2, "bench"))])
    context = built.create_context()
    sim = Simulator(built.diagram, context)
    sim.Initialize()
    sim.AdvanceTo(0.5)
    steps = sim.get_num_steps_taken() / 0.5
    c = lcm_cfg.lcm
    sys_ = built.systems
    stereo, reach = sys_["stereo"], sys_["reach"]
    frame = stereo.frame(stereo.GetMyContextFromRoot(context))
    status = reach.status_output_port().Eval(built.subcontext("reach", context))
    cloud = cloud_message(frame.cloud, frame.X_WC, c.cloud_max_points).encode()
    status_bytes = status_message(status, 0.5).encode()
    picks, picks_ctx = sys_["lcm.picks"], built.subcontext("lcm.picks", context)
    convert = sys_["lcm.reach_status"]
    viewer, viewer_ctx = sys_["lcm.viewer"], built.subcontext("lcm.viewer", context)
    receiver, receiver_ctx = sys_["lcm.commands"], built.subcontext("lcm.commands", context)
    # Scratch states for the update handlers to write into (the Context's own stay as they are).
    picks_out = picks.CreateDefaultContext().get_mutable_state()
    receiver_out = receiver.CreateDefaultContext().get_mutable_state()
    rows = [
        ("cloud: lcmt_point_cloud made + encoded", _ms(lambda: cloud_message(
            frame.cloud, frame.X_WC, c.cloud_max_points).encode(), 20), 1 / c.cloud_period),
        (f"cloud: published on udpm ({len(cloud) / 1000:.0f} kB)",
         _ms(lambda: lcm.Publish("BENCH_CLOUD", cloud), 20), 1 / c.cloud_period),
        ("goal + status: made (ReachStatusToLcm, the reach's status computed again)",
         _ms(lambda: _convert(convert, context)), 1 / c.status_period),
        ("goal + status: encoded + published", _ms(lambda: (
            lcm.Publish("BENCH_STATUS", status_message(status, 0.5).encode()),
            lcm.Publish("BENCH_STATUS", status_bytes))), 1 / c.status_period),
        ("picks: publish event (nothing new)", _ms(lambda: picks._publish(picks_ctx), 500),
         1 / c.pick_period),
        ("picks: update event", _ms(lambda: picks._update(picks_ctx, picks_out), 500),
         1 / c.pick_period),
        ("viewer: DrakeVisualizer draw", _ms(lambda: viewer.ForcedPublish(viewer_ctx), 50),
         1 / c.viewer_period),
        ("LcmInterfaceSystem: HandleSubscriptions per step", _ms(
            lambda: lcm.HandleSubscriptions(0), 2000), steps),
        ("inbox counters into the Context", _ms(lambda: receiver._poll(
            receiver_ctx, receiver_out), 500), 1 / c.poll_period),
    ]
    built.close()
    return rows


def _convert(convert, root_context) -> None:
    """Both messages computed afresh, as at a publish after the state changed (setting the
    time invalidates the cached outputs, the reach's status among them)."""
    root_context.SetTime(root_context.get_time())
    sub = convert.GetMyContextFromRoot(root_context)
    convert.goal_output_port().Eval(sub)
    convert.status_output_port().Eval(sub)


def click_to_goal(width: int, height: int, via_lcm: bool) -> tuple[float, float]:
    """(simulated s, wall s) from a click at 0.45 s to the reach's goal_time."""
    lcm = DrakeLcm(URL)
    built = build_diagram(_config(width, height, True, commands=True), lcm=lcm)
    context = built.create_context()
    sim = Simulator(built.diagram, context)
    sim.Initialize()
    sim.AdvanceTo(0.45)
    u, v = _shifter_pixel(built, context)
    reach_ctx = built.subcontext("reach", context)
    wall0 = time.perf_counter()
    if via_lcm:
        lcm.Publish("PICKREACH_CLICK", click_bytes(u, v, 0.4))
    else:
        built.click_queue.put(Click(u, v, 0.4, "page"))
    t = 0.45
    while t < 2.0:
        t += 0.002
        sim.AdvanceTo(t)
        status = built.systems["reach"].status_output_port().Eval(reach_ctx)
        if status.goal_time is not None:
            break
    wall = time.perf_counter() - wall0
    built.close()
    return (status.goal_time - 0.45 if status.goal_time is not None else float("nan")), wall


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.bench_lcm", description=__doc__)
    parser.add_argument("--resolution", default="1024x544", metavar="WxH")
    parser.add_argument("--seconds", type=float, default=3.0, metavar="S")
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args(argv)
    width, height = (int(x) for x in args.resolution.split("x"))
    print_header("bench_lcm: what LCM costs the loop, click over LCM to goal")
    runs = {False: [], True: []}
    for k in range(args.repeats):
        for lcm in (False, True):
            progress(f"run {k + 1}/{args.repeats}, LCM {'on' if lcm else 'off'}")
            runs[lcm].append(cpu_per_sim_second(width, height, lcm, args.seconds)[0])
    off, on = float(np.median(runs[False])), float(np.median(runs[True]))
    print_table(f"1. CPU per simulated second, {width}x{height}, deterministic, "
                f"{args.seconds:g} simulated s per run (median of {args.repeats})",
                ["LCM", "CPU s per sim s", "runs"],
                [["off", f"{off:.3f}", " ".join(f"{x:.3f}" for x in runs[False])],
                 ["on (defaults, cloud on)", f"{on:.3f}", " ".join(f"{x:.3f}" for x in
                                                                     runs[True])],
                 ["difference", f"{on - off:+.3f}", f"{(on - off) / off * 100:+.1f}% of off"]])
    progress("the parts' costs")
    rows = part_costs(width, height)
    total = sum(ms * rate for _, ms, rate in rows)
    print_table("2. Each LCM part's own CPU (thread time, so the other processes on the shared "
                "cores do not count), at the default rates",
                ["part", "ms each", "per sim s", "ms per sim s"],
                [[n, f"{ms:.3f}", f"{rate:.0f}", f"{ms * rate:.1f}"] for n, ms, rate in rows]
                + [["total", "", "", f"{total:.1f}"]],
                notes=[f"{total:.0f} ms per simulated s = {total / 10:.1f}% of one CPU second, "
                       f"{total / (off * 1000) * 100:.1f}% of the {off:.2f} CPU s the loop "
                       f"spends per simulated s without LCM (table 1)"])
    progress("click to goal")
    page = click_to_goal(width, height, False)
    over = click_to_goal(width, height, True)
    print_table("3. Click to goal (ReachStatus.goal_time; the feasibility check included)",
                ["click", "simulated ms", "wall ms"],
                [["ClickQueue.put (the page's door)", f"{page[0] * 1000:.0f}",
                  f"{page[1] * 1000:.0f}"],
                 ["PICKREACH_CLICK over udpm", f"{over[0] * 1000:.0f}", f"{over[1] * 1000:.0f}"]])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
