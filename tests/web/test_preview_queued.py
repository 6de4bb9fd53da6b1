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


@pytest.mark.timeout(120)
def test_browser_a_queued_preview_gets_its_resolution_and_verdict_from_the_status(page):
    """click_timeout 0: every POST is answered 202 before the simulation steps. The page says
    the preview is queued (Execute off, not "would be rejected"); once the simulation steps,
    the status's resolution (by queue number) and the verdict enable Execute, and Enter sends
    the previewed click."""
    from playwright.sync_api import expect

    queue, consumer = ClickQueue(), PreviewConsumer()
    with PickServer(click_queue=queue, port=0, click_timeout=0.0) as server:
        wait_until_serving(server)
        publish = server.publish_status
        server.publish_status = lambda status: publish(
            {**status, "preview": consumer.last_preview})
        sim = StereoSim(server, queue, consumer)
        sim.step(3)
        open_page(page, server.url)                     # "preview before executing" on
        page.wait_for_function("() => window.pickreach && window.pickreach.state.displayedStamp"
                               " !== null && document.getElementById('cloud').naturalWidth > 0")
        shown = page.evaluate("() => window.pickreach.state.displayedStamp")
        box = page.locator("#cloud").bounding_box()
        u0, v0 = 40, 20
        page.mouse.click(box["x"] + (u0 + 0.5) * box["width"] / W,
                         box["y"] + (v0 + 0.5) * box["height"] / H)
        text, execute = page.locator("#preview-text"), page.locator("#execute-button")
        expect(text).to_contain_text("the simulation has not resolved the preview yet (queued")
        expect(text).to_contain_text("s so far")
        expect(page.locator("#preview-panel")).to_have_attribute("data-verdict", "pending")
        expect(execute).to_be_disabled()
        queued = page.evaluate("() => window.pickreach.state.preview.queued")
        assert queued["index"] == 1 and consumer.previews == 0 and len(queue) == 1

        assert sim.run_until(lambda: consumer.previews >= 1)
        expect(text).to_contain_text("the reach would take it")
        expect(execute).to_be_enabled()
        resolved = page.evaluate("() => window.pickreach.state.preview.resolved")
        assert resolved["click_index"] == 1 and resolved["preview_seq"] == 1, resolved
        assert resolved["accepted"] is True
        page.keyboard.press("Enter")
        assert sim.run_until(lambda: len(consumer.handled) >= 1)
        click, result = consumer.handled[0]
        assert (math.floor(click.u + 0.5), math.floor(click.v + 0.5)) == (u0, v0)
        assert click.image_stamp == shown and not click.preview and result["accepted"]
        errors = [e for e in page.errors if "net::" not in e]
        assert not errors, errors
    assert server.internal_errors == 0
