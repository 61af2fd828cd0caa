"""Uploads in headless Chromium: the same file uploaded twice through the button starts twice, the
uploader's progress notification completes, failed reconstructions leave one error notification, and a
browser that connects afterwards is shown no stale "Uploading undefined" notification."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from refu.pipeline import Reconstructor
from refu_viewer.app import ViewerApp, ViewerConfig
from refu_viewer.snapshot import CHROMIUM_ARGS, free_port, wait_for
from refu_viewer.viser_patches import buffered_upload_acks

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
playwright_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install playwright)")
if not Path(CHROMIUM).is_file():
    pytest.skip("Debian's chromium is not installed (apt-get install chromium)", allow_module_level=True)


def _notes(page, text: str) -> int:
    return page.locator(".mantine-Notification-root").filter(has_text=text).count()


def test_uploads_restart_notify_once_and_leave_nothing_stale(viewer_checkpoint, tmp_path):
    photo = tmp_path / "photo.png"
    img = np.full((64, 64, 4), 255, np.uint8)
    img[..., 3] = 0
    img[8:60, 24:40, 3] = 255
    cv2.imwrite(str(photo), img)
    config = ViewerConfig(preview_height=16, full_height=32, cache_resolution=32, grid_resolutions=("32",),
                          grid_resolution="32")
    # The untrained test checkpoint has no body estimator: every upload without a body fails, on purpose.
    app = ViewerApp(Reconstructor.from_checkpoint(viewer_checkpoint), port=free_port(), config=config)
    try:
        with playwright_api.sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": 1100, "height": 900})
            page.goto(app.url)
            wait_for(lambda: app.worker_count() == 1, 30, "the browser's connection")
            for n in (1, 2):
                with page.expect_file_chooser() as chooser:
                    page.get_by_text("Upload image (starts)").click()
                chooser.value.set_files(str(photo))
                wait_for(lambda: f"Upload {n}:" in app.panels.upload_state.content, 30, f"upload {n}")
                wait_for(lambda: f"(job {n})" in app.panels.status.content, 60, f"job {n} to fail")
            page.get_by_text("File uploaded successfully.").first.wait_for(timeout=10000)
            page.wait_for_timeout(1000)
            assert _notes(page, "Reconstruction failed") == 1  # the second replaced the first
            assert "photo.png" in page.locator(".mantine-Notification-root").filter(
                has_text="Reconstruction failed").inner_text()
            assert buffered_upload_acks(app.server) == 0

            late = browser.new_page()
            late.goto(app.url)
            wait_for(lambda: app.worker_count() == 2, 30, "the second browser's connection")
            late.wait_for_timeout(2000)
            assert _notes(late, "Uploading") == 0
            browser.close()
    finally:
        app.close()
