"""The body fit in headless Chromium (Debian's, through Playwright), two browsers open: a yaw typed into the
"Body fit" folder of one reaches the server's draft and shows in the other (the panel is shared), a
phenotype typed in the other joins the same draft (no edit lost), "Re-run from body" in the first lands a
reconstruction of the body with both edits from the kept inputs, and "Undo" in the second brings the first
reconstruction back."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import pytest

from refu.body.model import BodyParams
from refu.pipeline import Reconstructor
from refu_viewer.app import ViewerApp, ViewerConfig
from refu_viewer.body_edit import facing_yaw
from refu_viewer.samples import Sample
from refu_viewer.snapshot import CHROMIUM_ARGS, free_port, wait_for

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
playwright_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install playwright)")
if not Path(CHROMIUM).is_file():
    pytest.skip("Debian's chromium is not installed (apt-get install chromium)", allow_module_level=True)
SAMPLE = Path(__file__).resolve().parents[2] / "assets" / "samples" / "heldout-subject_00001"


def number_box(page, label: str):
    """The number box beside the slider labelled ``label``."""
    found = page.locator("label").filter(has_text=re.compile(f"^{re.escape(label)}$"))
    slider = page.locator(f"[id='{found.get_attribute('for')}']")
    return slider.locator("xpath=..").locator("input.mantine-NumberInput-input")


def open_folder(page, folder: str, label: str, *, tries: int = 3) -> None:
    """Click the GUI folder ``folder`` until the number box ``label`` inside it shows. A click can land before
    the folder's contents are built, or on a folder that was already open (which closes it); the next click
    then opens it."""
    for attempt in range(tries):
        page.get_by_text(folder, exact=True).dispatch_event("click")
        try:
            number_box(page, label).wait_for(timeout=10000)
            return
        except playwright_api.TimeoutError:
            if attempt + 1 == tries:
                raise


def type_into(page, label: str, value: str, *, folder: str = "Body fit") -> None:
    """Type ``value`` into the number box ``label``, opening ``folder`` again where the box is hidden: under
    load the panel's update after a reconstruction can reach the page after the folder was opened and
    rebuild it closed (a fresh-clone CI run beside a training job failed so, the box found but not visible)."""
    box = number_box(page, label)
    if not box.is_visible():
        open_folder(page, folder, label)
        box = number_box(page, label)
    box.fill(value)
    box.press("Enter")


def test_two_browsers_edit_one_body_re_run_and_undo(viewer_checkpoint, anny_body, tmp_path):
    body = BodyParams.load(SAMPLE / "body.json")
    config = ViewerConfig(preview_height=16, full_height=32, still_after=0.1, cache_resolution=32,
                          grid_resolutions=("32",), grid_resolution="32")
    sample = Sample(name="bundled", image=SAMPLE / "image.png", mask=SAMPLE / "mask.png", body=body)
    app = ViewerApp(Reconstructor.from_checkpoint(viewer_checkpoint, body_model=anny_body), samples=[sample],
                    port=free_port(), config=config)
    app.panels.live.value = False  # no volume-rendered frames: two software-WebGL pages share the CPU already
    try:
        with playwright_api.sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            pages = [browser.new_page(viewport={"width": 1100, "height": 900}) for _ in range(2)]
            for n, page in enumerate(pages, start=1):
                page.goto(app.url)
                wait_for(lambda n=n: app.worker_count() == n, 30, f"browser {n}'s connection")
            pages[0].get_by_text("Reconstruct sample").click()
            wait_for(lambda: app.current is not None and app.body.history.top is not None, 180, "the reconstruction")
            first = app.current
            for page in pages:
                # The folder sits below the fold of the panel's own scroll box: click it where it is.
                open_folder(page, "Body fit", "Facing (yaw)")

            type_into(pages[0], "Facing (yaw)", "45")
            wait_for(lambda: abs(facing_yaw(app.body.history.draft) - 45.0) < 1e-6, 20, "the yaw edit")
            wait_for(lambda: number_box(pages[1], "Facing (yaw)").input_value() == "45", 20,
                     "the edit to show in the other browser")
            type_into(pages[1], "Shape weight", "0.8")
            wait_for(lambda: app.body.history.draft.shape["weight"] == pytest.approx(0.8), 20, "the second edit")
            assert facing_yaw(app.body.history.draft) == pytest.approx(45.0)  # the first edit is kept
            wait_for(lambda: app.body._edited_handle is not None, 30, "the edited body's preview")

            pages[0].get_by_text("Re-run from body").dispatch_event("click")
            wait_for(lambda: app.current.number > first.number, 180, "the re-run")
            edited = app.current.rec
            assert edited.inputs is first.rec.inputs and "inputs" not in edited.timings
            assert facing_yaw(edited.posed.params) == pytest.approx(45.0)
            assert edited.posed.params.shape["weight"] == pytest.approx(0.8)

            undo = pages[1].get_by_role("button", name="Undo")
            wait_for(undo.is_enabled, 20, "the second browser to offer undo")  # a disabled button ignores clicks
            undo.dispatch_event("click")
            wait_for(lambda: app.current.rec is first.rec, 60, "the undo")
            assert app.body.history.draft == body
            wait_for(lambda: number_box(pages[0], "Facing (yaw)").input_value() == f"{facing_yaw(body):.0f}", 20,
                     "the first browser to follow the undo")
            pages[0].screenshot(path=str(tmp_path / "body.png"))
            browser.close()
    finally:
        app.close()
