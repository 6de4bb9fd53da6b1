"""Fixtures of the page's tests (tests/web/rig.py has the rig itself)."""

from __future__ import annotations

import concurrent.futures

import pytest

from diagram.click_queue import ClickQueue
from diagram.pick_server import PickServer
from tests.web.rig import (
    CloudPickConsumer,
    StereoSim,
    wait_until_serving,
)


@pytest.fixture
def queue() -> ClickQueue:
    return ClickQueue()


@pytest.fixture
def consumer() -> CloudPickConsumer:
    return CloudPickConsumer()


@pytest.fixture
def server(queue):
    with PickServer(click_queue=queue, port=0, click_timeout=30.0) as pick_server:
        wait_until_serving(pick_server)
        yield pick_server
    assert pick_server.internal_errors == 0


@pytest.fixture
def sim(server, queue, consumer) -> StereoSim:
    return StereoSim(server, queue, consumer)


@pytest.fixture
def background():
    with concurrent.futures.ThreadPoolExecutor(max_workers=4) as pool:
        yield pool


