"""Fixtures of the page's tests (tests/web/rig.py has the rig itself)."""

from __future__ import annotations

import concurrent.futures
import os

import pytest

from diagram.click_queue import ClickQueue
from diagram.pick_server import PickServer
from tests.web.rig import (
    CHROMIUM,
    CHROMIUM_ARGS,
    CloudPickConsumer,
    StereoSim,
    new_tab,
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


@pytest.fixture(scope="module")
def browser():
    if not os.path.exists(CHROMIUM):
        pytest.skip(f"{CHROMIUM} is missing (Debian's chromium package); the browser tests "
                    f"need it")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright:
        chromium = playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield chromium
        chromium.close()


@pytest.fixture
def page(browser):
    tab = new_tab(browser, 1400, 1300, 20_000)
    yield tab
    tab.context.close()
