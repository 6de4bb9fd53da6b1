"""Replay a click offline: what would a click at this pixel of this recorded cloud have given?

    python -m examples.repick out/run.mcap --stamp 0.4 --pixel 262.8 120.5
    python -m examples.repick out/run.mcap --stamp 3.4 --pixel 806.2 273.4 --mode wheel
    python -m examples.repick out/run.mcap --list          # the recorded stamps and picks

It loads the cloud of that stamp from the recording (triangulated again from its
/stereo/disparity with the stereo system's own function, so it is the live cloud to the bit),
and runs the selector's own ``robust_pick`` (and, for ``--mode wheel|handle``, its
``resolve_grasp``: the shape fit and the grasp) with the run's own settings, read from the
file. A wheel click here is fitted from its own seed alone (live, up to three clicks within
4 s are pooled); a handle's approach direction comes from the recorded /tf (20 Hz, where the
live selector interpolates the 100 Hz transform store: the grasp may differ in the last bits).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys

from diagram.config import BLOCK_SIZE, STANDOFF, GraspConfig, SelectorConfig
from diagram.systems.click_pick import PickResult, robust_pick
from diagram.systems.click_selector import ClickToPointSelector
from diagram.systems.recording_reader import Recording
from diagram.systems.transform_buffer import TransformBuffer
from diagram.types import CLICK_MODES, ApproachTarget, Click
from examples.common import describe_pick


def _section(run_config: dict | None, name: str, cls):
    """The run's config section (the defaults for a recording without one)."""
    values = (run_config or {}).get(name) or {}
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})


def transforms_from(recording: Recording, cache_duration: float = 1e9) -> TransformBuffer:
    """The recorded /tf as a TransformBuffer (every sample kept)."""
    buffer = TransformBuffer(cache_duration)
    from pydrake.common.eigen_geometry import Quaternion
    from pydrake.math import RigidTransform

    for m in recording.messages(["/tf"]):
        for tf in m.value.transforms:
            r, p = tf.rotation, tf.translation
            X = RigidTransform(Quaternion(r.w, r.x, r.y, r.z), [p.x, p.y, p.z])
            stamp = tf.timestamp.seconds + tf.timestamp.nanos * 1e-9
            buffer.set_transform(tf.parent_frame_id, tf.child_frame_id, stamp, X)
    return buffer


def repick(path, stamp: float, u: float, v: float, mode: str = "point") -> PickResult:
    """The selector's outcome of a click at (u, v) on the recorded cloud stamped ``stamp``."""
    if mode not in CLICK_MODES:
        raise ValueError(f"mode={mode!r} must be one of {', '.join(CLICK_MODES)}")
    recording = Recording(path)
    cfg = recording.run_config()
    selector_cfg = _section(cfg, "selector", SelectorConfig)
    block = ((cfg or {}).get("stereo") or {}).get("block_size", BLOCK_SIZE)
    cloud = recording.cloud(stamp)
    click = Click(float(u), float(v), cloud.header.stamp, "repick", mode=mode)
    result = robust_pick(cloud, click, selector_cfg, block)
    if result.accepted and mode != "point":
        selector = ClickToPointSelector(
            config=selector_cfg, block_size=block, grasp=_section(cfg, "grasp", GraspConfig),
            standoff=((cfg or {}).get("reach") or {}).get("standoff", STANDOFF))
        result, _ = selector.resolve_grasp(cloud, click, result, (), transforms_from(recording),
                                           cloud.header.stamp)
    if result.accepted:
        # The normal as the selector publishes it (ApproachTarget normalizes it once more).
        target = ApproachTarget(result.point.header, result.point.point, result.normal)
        result = dataclasses.replace(result, normal=target.normal)
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m examples.repick",
        description="Run the selector on a recorded cloud: what a click at a pixel of the "
                    "image stamped T gave (or would have given).")
    parser.add_argument("recording", metavar="FILE.mcap")
    parser.add_argument("--stamp", type=float, metavar="T",
                        help="the image's stamp (s), as the /picks message or the terminal's "
                             "'at stamp' says")
    parser.add_argument("--pixel", nargs=2, type=float, metavar=("U", "V"),
                        help="the pixel: U column, V row")
    parser.add_argument("--mode", choices=CLICK_MODES, default="point")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    parser.add_argument("--list", action="store_true",
                        help="list the recorded cloud stamps and the picks made live")
    args = parser.parse_args(argv)
    recording = Recording(args.recording)
    if args.list:
        stamps = recording.stamps()
        print(f"{len(stamps)} clouds" + (f", {stamps[0]:.4f} to {stamps[-1]:.4f} s"
                                         if stamps else ""))
        for m in recording.messages(["/picks"]):
            print(f"[t={m.t:7.2f}] {describe_pick(m.value)} (image stamp "
                  f"{m.value['image_stamp']})")
        return 0
    if args.stamp is None or args.pixel is None:
        parser.error("give --stamp T and --pixel U V (or --list)")
    try:
        result = repick(args.recording, args.stamp, *args.pixel, mode=args.mode)
    except ValueError as e:
        print(e, file=sys.stderr)
        return 2
    out = result.to_dict()
    print(json.dumps(out, indent=2) if args.json else describe_pick(out))
    return 0 if result.accepted else 1


if __name__ == "__main__":
    sys.exit(main())
