"""A preview the simulation has not resolved within the server's click_timeout (a busy machine):
the POST answers 202 "queued" with the click's queue number, the status carries the selector's
resolution of the newest preview with that number, and the page takes it from there (then the
reach's verdict) instead of showing the 202 as a rejection with Execute off for good."""

from __future__ import annotations

import math

import pytest

from diagram.click_queue import ClickQueue
from diagram.pick_server import PickServer
from diagram.types import Click
from tests.web.rig import CloudPickConsumer, H, StereoSim, W, open_page, wait_until_serving


class PreviewConsumer(CloudPickConsumer):
    """The rig's consumer that also keeps its newest preview's answer with the click's queue
    number, as the diagram's status has it (page_publisher.status_of's "preview")."""

    def __init__(self) -> None:
        super().__init__()
        self.last_preview: dict | None = None
        self.hold_verdict = False   # True: the verdict stays the last one given (a slow check)
        self._verdict = super().preview_verdict()

    def preview_verdict(self) -> dict:
        if not self.hold_verdict:
            self._verdict = super().preview_verdict()
        return self._verdict

    def resolve_clicks(self, queue: ClickQueue) -> list[dict]:
        numbers = [i for i, click in queue.pending(self.taken) if click.preview]
        results = super().resolve_clicks(queue)  # in order; a preview queued meanwhile is last
        for index, result in zip(numbers, [r for r in results if r.get("preview")],
                                 strict=False):
            self.last_preview = {**result, "click_index": index}
        return results


def test_a_click_not_answered_within_click_timeout_is_202_with_its_queue_number():
    queue = ClickQueue()
    server = PickServer(click_queue=queue, port=0, click_timeout=0.0)  # not started: submit
    answers = [server.submit(Click(1.0, 2.0, image_stamp=0.1, preview=True)) for _ in range(2)]
    assert [code for code, _ in answers] == [202, 202]
    assert [a["click_index"] for _, a in answers] == [1, 2]
    assert [number for number, _ in queue.pending(0)] == [1, 2]
    assert all(a["accepted"] is None and a["reason"].startswith("queued") for _, a in answers)


def test_the_status_preview_carries_the_click_queue_number_of_the_newest_preview():
    from diagram.config import Config
    from diagram.page_publisher import status_of
    from diagram.systems.click_pick import PickResult
    from diagram.systems.click_selector import SelectorStatus

    sel = SelectorStatus(preview_result=PickResult(True, "", (1.0, 2.0), 0.5, click_index=7),
                         num_previews=3)
    preview = status_of({"selector_status": sel}, sim_time=1.0, config=Config())["preview"]
    assert (preview["click_index"], preview["preview_seq"], preview["preview"]) == (7, 3, True)
    assert status_of({"selector_status": SelectorStatus()}, sim_time=1.0,
                     config=Config())["preview"] is None


class QueuedPage:
    """A PickServer answering every POST at once (click_timeout 0: 202 before the simulation
    steps), the rig's simulation publishing the newest preview's answer in the status, and
    the page open on it with "preview before executing" on."""

    def __init__(self, page) -> None:
        self.queue, self.consumer = ClickQueue(), PreviewConsumer()
        self.server = PickServer(click_queue=self.queue, port=0, click_timeout=0.0).start()
        wait_until_serving(self.server)
        publish = self.server.publish_status
        self.server.publish_status = lambda status: publish(
            {**status, "preview": self.consumer.last_preview})
        self.sim = StereoSim(self.server, self.queue, self.consumer)
        self.sim.step(3)
        self.page = page
        open_page(page, self.server.url)
        page.wait_for_function("() => window.pickreach && window.pickreach.state.displayedStamp"
                               " !== null && document.getElementById('cloud').naturalWidth > 0")
        self.shown = page.evaluate("() => window.pickreach.state.displayedStamp")

    def click(self, u: int, v: int) -> None:
        box = self.page.locator("#cloud").bounding_box()
        self.page.mouse.click(box["x"] + (u + 0.5) * box["width"] / W,
                              box["y"] + (v + 0.5) * box["height"] / H)

    def close(self) -> None:
        self.server.stop()
        assert self.server.internal_errors == 0
        errors = [e for e in self.page.errors if "net::" not in e]
        assert not errors, errors


@pytest.mark.timeout(120)
def test_browser_a_queued_preview_gets_its_resolution_and_verdict_from_the_status(page):
    """The page says the preview is queued (Execute off, not "would be rejected"); once the
    simulation steps, it takes the status's resolution (by queue number) and says the check is
    running until the verdict comes; the verdict enables Execute, and Enter sends the
    previewed click."""
    from playwright.sync_api import expect

    rig = QueuedPage(page)
    try:
        u0, v0 = 40, 20
        rig.click(u0, v0)
        text, execute = page.locator("#preview-text"), page.locator("#execute-button")
        expect(text).to_contain_text("the simulation has not resolved the preview yet (queued")
        expect(text).to_contain_text("s so far")
        expect(page.locator("#preview-panel")).to_have_attribute("data-verdict", "pending")
        expect(execute).to_be_disabled()
        queued = page.evaluate("() => window.pickreach.state.preview.queued")
        assert queued["index"] == 1 and rig.consumer.previews == 0 and len(rig.queue) == 1

        # Resolved, its verdict not in yet (the check still running): the panel says so.
        rig.consumer.hold_verdict = True
        assert rig.sim.run_until(lambda: rig.consumer.previews >= 1)
        expect(text).to_contain_text("checking whether the reach would take it… (")
        expect(text).to_contain_text("s so far")
        expect(execute).to_be_disabled()
        rig.consumer.hold_verdict = False
        rig.sim.step()
        expect(text).to_contain_text("the reach would take it ·")
        expect(execute).to_be_enabled()
        resolved = page.evaluate("() => window.pickreach.state.preview.resolved")
        assert resolved["click_index"] == 1 and resolved["preview_seq"] == 1, resolved
        assert resolved["accepted"] is True
        page.keyboard.press("Enter")
        assert rig.sim.run_until(lambda: len(rig.consumer.handled) >= 1)
        click, result = rig.consumer.handled[0]
        assert (math.floor(click.u + 0.5), math.floor(click.v + 0.5)) == (u0, v0)
        assert click.image_stamp == rig.shown and not click.preview and result["accepted"]
    finally:
        rig.close()


@pytest.mark.timeout(120)
def test_browser_a_queued_preview_replaced_by_another_clients_says_so_and_a_new_click_works(
        page):
    """Another client's preview is resolved in the same step as the page's queued one: the
    status shows only the newer, and the page says its preview's verdict went by (not
    "queued" for ever); clicking again gets a verdict."""
    from playwright.sync_api import expect

    rig = QueuedPage(page)
    try:
        text = page.locator("#preview-text")
        rig.click(40, 20)
        expect(text).to_contain_text("the simulation has not resolved the preview yet (queued")
        code, other = rig.server.submit(Click(10.0, 10.0, image_stamp=rig.shown, source="api",
                                              preview=True))
        assert code == 202 and other["click_index"] == 2
        assert rig.sim.run_until(lambda: rig.consumer.previews >= 2)
        expect(text).to_contain_text("no verdict: another preview (queued #2) was resolved "
                                     "after this one (#1)")
        expect(page.locator("#execute-button")).to_be_disabled()
        rig.click(40, 20)
        expect(text).to_contain_text("(queued")
        assert rig.sim.run_until(lambda: rig.consumer.previews >= 3)
        expect(text).to_contain_text("the reach would take it")
        expect(page.locator("#execute-button")).to_be_enabled()
        assert page.evaluate("() => window.pickreach.state.preview.resolved.click_index") == 3
    finally:
        rig.close()
