"""Shared fixtures: small diagrams without Meshcat or the pick page."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from diagram.config import Config

# The stereo rate of the tests that run sequences through the cameras, as the operator does
# (the scenarios, scripted_reach, bench_sequences' run): 5 frames per simulated second, the
# default's half. It is still above what the operator gets: in real time on this machine
# the matcher keeps 2.0-2.5 Hz with the page open and 4.6 Hz without (README, bench_realtime),
# and at 10 Hz deterministic those tests spent over a third of their CPU matching frames
# nobody clicked on (the operator scenario: 74 -> 46 CPU s).
OPERATOR_STEREO_RATE = 5.0


def bare_config(**sections) -> Config:
    """The robot in the cabin, no stereo, selector or reach, no Meshcat."""
    cfg = Config(with_stereo=False, with_selector=False, with_reach=False)
    return cfg.with_overrides(meshcat={"enabled": False}, **sections)


def full_config(**sections) -> Config:
    """Every system, no Meshcat, no page."""
    return Config().with_overrides(meshcat={"enabled": False},
                                   **sections)


@pytest.fixture
def bare():
    return bare_config()


# ------------------------------------------------------------------ the order of the suite
# `make test` runs on two xdist workers. In file order some of the slowest files (the
# running example's browser tests, the operator scenarios) came late, and one worker ran them
# alone while the other idled. tests/durations.json holds each test's last measured
# duration; the suite runs its files longest first, so the two workers finish together.
# `make test PYTEST_ARGS=--record-durations` measures it again (a test it does not know
# counts as 1 s).

DURATIONS = Path(__file__).with_name("durations.json")
_UNKNOWN = 1.0      # s, where a test without a measured duration is placed


def pytest_addoption(parser):
    parser.addoption("--record-durations", action="store_true",
                     help="write each test's duration (setup + call + teardown, s) to "
                          f"{DURATIONS.name}: the longest-first order of the next runs")


def _known() -> dict:
    try:
        return json.loads(DURATIONS.read_text())
    except (OSError, ValueError):
        return {}


def pytest_collection_modifyitems(session, config, items):
    """Files longest first (a file's tests stay together and in their order, so a
    module-scoped fixture is built once per worker, not once per test)."""
    known = _known()
    total: dict[str, float] = {}
    for item in items:
        path = item.nodeid.split("::")[0]
        total[path] = total.get(path, 0.0) + known.get(item.nodeid, _UNKNOWN)
    items.sort(key=lambda item: -total[item.nodeid.split("::")[0]])


_measured: dict[str, float] = {}


def pytest_runtest_logreport(report):
    _measured[report.nodeid] = _measured.get(report.nodeid, 0.0) + report.duration


def pytest_sessionfinish(session, exitstatus):
    config = session.config
    if not config.getoption("--record-durations") or hasattr(config, "workerinput"):
        return       # xdist: the controller, which sees every worker's reports, writes it
    known = _known() | {k: round(v, 2) for k, v in _measured.items()}
    DURATIONS.write_text(json.dumps(dict(sorted(known.items(), key=lambda kv: -kv[1])),
                                    indent=0) + "\n")
