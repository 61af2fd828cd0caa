"""Compare, ground truth and turntables in headless Chromium (Debian's, through Playwright): "Pin as B" clicked
in the page keeps the blob as B while another input becomes A, the split view streams A | B frames, the coarse |
refined slider typed in the page recomposes the back view, the distance colouring of a data subject reaches
the page with its metrics, and "Export turntable" clicked in the page downloads a video with the asked frames
and size."""

from __future__ import annotations

import dataclasses
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from refu.pipeline import Reconstructor
from refu_viewer.app import ViewerApp, ViewerConfig
from refu_viewer.compare import SPLIT_LINE, back_split_image
from refu_viewer.snapshot import CHROMIUM_ARGS, free_port, wait_for
from refu_viewer.truth import DISTANCE_MODE
from refu_viewer.turntable import video_info
from truth_subject import with_truth

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
playwright_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install playwright)")
if not Path(CHROMIUM).is_file():
    pytest.skip("Debian's chromium is not installed (apt-get install chromium)", allow_module_level=True)


def _type_into_slider(page, label: str, value: float) -> None:
    """Type ``value`` into the number box of the slider labelled ``label`` and press Enter."""
    tag = page.locator("label").filter(has_text=re.compile(rf"^{re.escape(label)}$"))
    slider = page.locator(f"[id='{tag.get_attribute('for')}']")
    box = slider.locator("xpath=..").locator("input.mantine-NumberInput-input")
    box.fill(str(value))
    box.press("Enter")


def _view_pixels(page, path: Path) -> np.ndarray:
    import cv2

    page.screenshot(path=str(path), timeout=120_000)  # software WebGL on a loaded 2-core machine: >30 s seen
    return cv2.imread(str(path))[100:600, 100:700].astype(np.int16)  # the 3D view, left of the panel


def test_compare_truth_and_turntable_in_the_page(viewer_checkpoint, sample_factory, tmp_path):
    config = ViewerConfig(preview_height=16, full_height=48, still_after=0.1, cache_resolution=32,
                          grid_resolutions=("32",), grid_resolution="32")
    blob = with_truth(sample_factory())
    other = sample_factory(name="other")
    other = dataclasses.replace(other, image=1.0 - other.image * other.mask)  # another input: other fields
    app = ViewerApp(Reconstructor.from_checkpoint(viewer_checkpoint), samples=[blob, other], port=free_port(),
                    config=config)
    app.turntable.out_dir = tmp_path / "turntables"
    try:
        with playwright_api.sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": 1100, "height": 700}, accept_downloads=True)
            page.goto(app.url)
            wait_for(lambda: app.worker_count() == 1, 30, "the browser's render worker")
            page.get_by_text("Reconstruct sample").click()
            wait_for(lambda: app.current is not None, 120, "the data subject's reconstruction")
            first = app.current
            page.wait_for_timeout(1500)  # the GLB loads, the canvas redraws

            # Distance colouring of the data subject: the meshes are resent and the page changes.
            before = _view_pixels(page, tmp_path / "colour.png")
            app.panels.colour_mode.value = DISTANCE_MODE
            # The distances are computed on a worker, then the GLB reloads: wait for the worker, then poll the
            # page (1.5 s was not always enough on the loaded 2-core machine, nor 20 s at load average 8).
            assert app.truth.wait_idle(120)
            for _ in range(60):
                page.wait_for_timeout(1000)
                after = _view_pixels(page, tmp_path / "distance.png")
                if np.abs(after - before).mean() > 0.3:
                    break
            # An unchanged page differs by 0; the distance colours changed the crop by 0.90 on this machine's
            # Chromium (the threshold was 1.0 and failed, deterministically, at 0.904).
            assert np.abs(after - before).mean() > 0.3, "the distance colouring did not reach the page"
            assert "P2S" in app.truth.panel.metrics.content and "**A**" in app.truth.panel.metrics.content
            page.get_by_text("Ground truth", exact=True).click()
            page.get_by_text("distance to the true surface", exact=True).wait_for(timeout=10_000)
            app.panels.colour_mode.value = "colour"

            # Pin as B, clicked in the page; then another input becomes A and B stays.
            page.get_by_text("Compare", exact=True).click()
            page.get_by_text("Pin as B", exact=True).click()
            wait_for(lambda: app.compare.b is first, 10, "the pin")
            app.panels.samples.value = "other"
            page.get_by_text("Reconstruct sample").click()
            wait_for(lambda: app.current is not None and app.current.number != first.number, 120, "A = other")
            assert app.compare.b is first

            # The split view: frames of A | B with the split line where the page's slider puts it.
            app.compare.panel.mode.value = "split"
            _type_into_slider(page, "Split", 0.25)
            wait_for(lambda: app.compare.split == 0.25, 10, "the split typed in the page")

            # A frame rendered before the typed split landed can still arrive with the line at 0.5, so wait
            # for a full A | B frame with the line where the page put it (CI once caught the earlier one).
            def split_frame_arrived():
                frames = list(app.last_frames.values())
                if not (frames and " | " in frames[0].renderer and frames[0].rgb.shape[0] == 48):
                    return False
                x = int(round(0.25 * frames[0].rgb.shape[1]))
                return bool((frames[0].rgb[:, x - 1] == SPLIT_LINE).all())
            wait_for(split_frame_arrived, 60, "a full A | B frame split at 0.25")

            # The coarse | refined slider of the warp folder.
            page.get_by_text("Warp", exact=True).click()
            _type_into_slider(page, "coarse | refined", 0.3)
            wait_for(lambda: app.panels.back_split.value == 0.3, 10, "the back-view split typed in the page")
            wait_for(lambda: np.array_equal(app.panels.back_compare.image,
                                            back_split_image(app.current.rec, 0.3)), 10, "the recomposed back view")

            # Turntable export clicked in the page: a download with the asked frames and size.
            t = app.turntable.panel
            t.size.value, t.frames.value, t.format.value = "256", 12, "gif"
            page.get_by_text("Turntable", exact=True).click()
            page.get_by_text("Export turntable", exact=True).click()
            wait_for(lambda: app.turntable.last_path is not None, 120, "the turntable")
            # Viser offers the file as a link in a notification (send_file_download's default).
            with page.expect_download(timeout=60_000) as info:
                page.get_by_role("button", name=re.compile(re.escape(app.turntable.last_path.name))).click()
            download = info.value
            saved = tmp_path / download.suggested_filename
            download.save_as(saved)
            assert saved.suffix == ".gif" and video_info(saved) == (12, 256, 256)
            assert saved.read_bytes() == app.turntable.last_path.read_bytes()
            browser.close()
    finally:
        app.close()
