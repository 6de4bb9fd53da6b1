"""rostopic echo for LCM: one decoded line per message on the channels given.

    python -m examples.lcm_echo                       # every PICKREACH_* channel
    python -m examples.lcm_echo PICKREACH_PICK
    python -m examples.lcm_echo 'DRAKE_POINT_CLOUD.*' --count 1

A message is decoded by its fingerprint as one of pickreach's types (diagram/lcm) or Drake's
lcmt_*; arrays longer than a few values (a cloud's bytes) are summarized by their length.
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import drake
from pydrake.lcm import DrakeLcm

from diagram.config import LcmConfig
from diagram.lcm import pickreach_lcm

MAX_ITEMS = 8


def _types() -> dict[bytes, type]:
    out = {}
    for module in (pickreach_lcm, drake):
        for name in dir(module):
            cls = getattr(module, name)
            if isinstance(cls, type) and hasattr(cls, "_get_packed_fingerprint"):
                out[cls._get_packed_fingerprint()] = cls
    return out


def _format(value) -> str:
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.6g}"
    if isinstance(value, bytes):
        return f"<{len(value)} bytes>"
    if isinstance(value, (list, tuple)):
        if len(value) > MAX_ITEMS:
            return f"[{len(value)} items]"
        return "[" + ", ".join(_format(v) for v in value) + "]"
    if hasattr(value, "__slots__"):
        return "{" + ", ".join(f"{k}: {_format(getattr(value, k))}" for k in value.__slots__) + "}"
    if isinstance(value, str):
        return repr(value)
    return str(value)


def describe(data: bytes, types: dict[bytes, type]) -> str:
    """One line for one message: its type and fields, or why it cannot be decoded."""
    cls = types.get(bytes(data[:8]))
    if cls is None:
        return f"<{len(data)} bytes of an unknown type, fingerprint {bytes(data[:8]).hex()}>"
    try:
        msg = cls.decode(bytes(data))
    except Exception as e:  # noqa: BLE001 - say what is wrong with it and go on
        return f"<{cls.__name__}, {len(data)} bytes, not decodable: {e}>"
    return f"{cls.__name__} {_format(msg)}"


def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m examples.lcm_echo",
        description="Print one decoded line per LCM message (pickreach's and Drake's types).")
    parser.add_argument("channels", nargs="*", default=["PICKREACH_.*"], metavar="CHANNEL",
                        help="channel names or regular expressions (default PICKREACH_.*)")
    parser.add_argument("--lcm-url", default=LcmConfig().url,
                        help="LCM URL (default %(default)s)")
    parser.add_argument("--count", type=int, default=None, metavar="N",
                        help="exit after N messages")
    parser.add_argument("--timeout", type=float, default=None, metavar="S",
                        help="exit after S wall seconds")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = make_parser().parse_args(argv)
    lcm = DrakeLcm(args.lcm_url)
    types = _types()
    seen = [0]

    def handler(channel: str, data: bytes) -> None:
        seen[0] += 1
        print(f"{channel} {describe(data, types)}", flush=True)

    for channel in args.channels:
        lcm.SubscribeMultichannel(channel, handler)
    deadline = None if args.timeout is None else time.monotonic() + args.timeout
    try:
        while args.count is None or seen[0] < args.count:
            if deadline is not None and time.monotonic() > deadline:
                break
            lcm.HandleSubscriptions(100)
    except KeyboardInterrupt:
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
