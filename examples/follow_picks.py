"""The 2013 notes' hand_follow_hmi as a process of its own: it listens to the picks a running
example publishes (PICKREACH_PICK) and sends the hand there (PICKREACH_GOAL_IN: the pick's
point and normal in its frame, at its stamp), one line per pick followed and per answer.

    python -m examples.hmi_reach --lcm --lcm-commands      # in one terminal
    python -m examples.follow_picks                        # in another

By default it follows previews (``PICKREACH_CLICK`` with preview set, or the page's preview):
an executed pick is already the arm's goal. ``--follow all`` also follows executed picks
(for an arm in another process than the one that picked).
"""

from __future__ import annotations

import argparse
import sys
import time

from pydrake.lcm import DrakeLcm

from diagram.config import LcmConfig
from diagram.lcm.pickreach_lcm import pick_t
from diagram.systems.lcm_messages import goal_in_bytes, stamp_of


def make_parser() -> argparse.ArgumentParser:
    d = LcmConfig()
    parser = argparse.ArgumentParser(
        prog="python -m examples.follow_picks",
        description="Listen to PICKREACH_PICK and send the hand to each accepted pick over "
                    "PICKREACH_GOAL_IN (the running example needs --lcm --lcm-commands).")
    parser.add_argument("--lcm-url", default=d.url, help="LCM URL (default %(default)s)")
    parser.add_argument("--follow", choices=("previews", "all"), default="previews",
                        help="which accepted picks to follow (default %(default)s)")
    parser.add_argument("--count", type=int, default=None, metavar="N",
                        help="exit once N goals have been answered (default: run until "
                             "Ctrl-C)")
    parser.add_argument("--timeout", type=float, default=None, metavar="S",
                        help="exit with status 1 after S wall seconds")
    parser.add_argument("--pick-channel", default=d.pick_channel)
    parser.add_argument("--goal-in-channel", default=d.goal_in_channel)
    return parser


class Follower:
    """Turns accepted picks into goal messages and counts the goals' answers."""

    def __init__(self, lcm: DrakeLcm, args) -> None:
        self._lcm, self._args = lcm, args
        self.sent = 0
        self.answered = 0
        self.lines: list[str] = []

    def _say(self, text: str) -> None:
        self.lines.append(text)
        print(text, flush=True)

    def on_pick(self, data: bytes) -> None:
        try:
            msg = pick_t.decode(data)
        except Exception as e:  # noqa: BLE001 - another type on the channel: say so, go on
            self._say(f"ignored a message that is not a pick_t: {e}")
            return
        if msg.mode == "goal":
            if msg.source == "lcm":
                self.answered += 1
                verdict = "accepted" if msg.accepted else f"rejected: {msg.reason}"
                self._say(f"goal #{msg.header.seq} {verdict}")
            return
        if not msg.accepted or (self._args.follow == "previews" and not msg.preview):
            return
        stamp = stamp_of(msg.header.utime)
        self._lcm.Publish(self._args.goal_in_channel, goal_in_bytes(
            msg.header.frame_name, stamp, msg.point, msg.normal, seq=self.sent + 1))
        self.sent += 1
        kind = "preview" if msg.preview else "pick"
        self._say(f"{kind} #{msg.header.seq}: hand to ({', '.join(f'{x:+.3f}' for x in msg.point)})"
                  f" m in {msg.header.frame_name} at {stamp:.4f} s")


def main(argv: list[str] | None = None) -> int:
    args = make_parser().parse_args(argv)
    lcm = DrakeLcm(args.lcm_url)
    follower = Follower(lcm, args)
    lcm.Subscribe(args.pick_channel, follower.on_pick)
    print(f"following {args.follow} on {args.pick_channel} ({args.lcm_url})", flush=True)
    deadline = None if args.timeout is None else time.monotonic() + args.timeout
    try:
        while args.count is None or follower.answered < args.count:
            if deadline is not None and time.monotonic() > deadline:
                print(f"timeout: {follower.answered} goals answered", file=sys.stderr)
                return 1
            lcm.HandleSubscriptions(100)
    except KeyboardInterrupt:
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
