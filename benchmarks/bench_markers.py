"""What a MeshcatMarkers draw costs, with a grasp target's torus fit, a goal with its approach
(arrow, ghost palm, palm frame), a picked point, a repelled arm body and a trail.

Run from the repository root as ``python -m benchmarks.bench_markers``. The rig is the robot,
the transform store and the markers (with a real Drake Meshcat, no browser connected), their
picked point, target and reach status given, simulated to 1 s. Each row times one call,
median and 90th percentile over ``--repeats`` calls at that Context (nothing changes between
calls):

- the periodic publish when Meshcat holds every value already (the steady state: every
  command computed and compared, none sent);
- the periodic publish with every value to send (the first draw after a change of all);
- ForcedPublish (every command sent, whatever Meshcat holds);
- the periodic update (the trail and the target's seq into the Context).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
from pydrake.systems.analysis import Simulator  # noqa: E402

from benchmarks.report import print_header, print_table  # noqa: E402
from diagram.build import build_diagram, start_meshcat  # noqa: E402
from diagram.config import Config, MeshcatConfig  # noqa: E402
from diagram.types import ApproachTarget, Header, PointStamped, ReachStatus  # noqa: E402


def rig():
    config = Config(with_stereo=False, with_selector=False, with_reach=False)
    built = build_diagram(config, meshcat=start_meshcat(MeshcatConfig(port=0)))
    context = built.create_context()
    sim = Simulator(built.diagram, context)
    sim.Initialize()
    sim.AdvanceTo(0.5)
    markers = built.systems["markers"]
    mc = markers.GetMyContextFromRoot(context)
    c = np.array([0.5, -0.3, 0.3])
    fit = {"accepted": True, "shape": "torus", "center": c.tolist(),
           "axis": [-0.8, 0.0, 0.6], "radius": 0.18, "tube_radius": 0.015}
    stamp = Header(0.4, "pelvis")
    goal = (0.45, -0.29, 0.25)
    markers.picked_point_input_port().FixValue(mc, PointStamped(stamp, np.array(goal), 1))
    markers.reach_status_input_port().FixValue(mc, ReachStatus(
        goal_pelvis=goal, normal_pelvis=(-1.0, 0.0, 0.0), pregrasp_pelvis=(0.37, -0.29, 0.25),
        repelled=("r_larm/dashboard",)))
    sim.AdvanceTo(1.0)
    # A target the markers' Context has not seen: its fit is within the window of the few
    # draws after a new target, so every call below draws it.
    markers.approach_target_input_port().FixValue(mc, ApproachTarget(
        stamp, c + [0.0, -0.18, 0.0], np.array([-1.0, 0.0, 0.0]), seq=1, grasp="wheel",
        palm_x=np.array([0.0, 0.0, 1.0]), fit=fit))
    return markers, mc, context


def timed(call, repeats: int) -> tuple[float, float]:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        call()
        times.append(time.perf_counter() - t0)
    times.sort()
    return statistics.median(times) * 1e3, times[int(0.9 * (len(times) - 1))] * 1e3


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=200)
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error(f"--repeats={args.repeats} must be >= 1")
    print_header("MeshcatMarkers: the cost of a draw")
    markers, mc, context = rig()
    state = markers.GetMyMutableContextFromRoot(context.Clone()).get_mutable_state()
    rows = []
    markers.ForcedPublish(mc)
    assert ("line", markers.path("fit/outline/0")) in markers._mirror.held   # the fit is drawn
    rows.append(("periodic publish, Meshcat holds every value",
                 *timed(lambda: markers._publish(mc), args.repeats), markers.last_sent()))

    def everything_new():
        markers._mirror.held.clear()
        markers._publish(mc)

    rows.append(("periodic publish, every value new", *timed(everything_new, args.repeats),
                 markers.last_sent()))
    rows.append(("ForcedPublish", *timed(lambda: markers.ForcedPublish(mc), args.repeats),
                 markers.last_sent()))
    rows.append(("periodic update (trail, target seq)",
                 *timed(lambda: markers._sample(mc, state), args.repeats), "-"))
    print_table(f"One call at the same Context, {args.repeats} repeats",
                ("call", "median (ms)", "p90 (ms)", "commands sent"),
                [(r[0], f"{r[1]:.3f}", f"{r[2]:.3f}", r[3]) for r in rows])
    return 0


if __name__ == "__main__":
    sys.exit(main())
