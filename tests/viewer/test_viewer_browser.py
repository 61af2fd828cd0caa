"""End to end in headless Chromium (Debian's, through Playwright): the page loads, the sample's
reconstruction arrives, the live view streams frames to this browser, a mesh toggled in the page and the
threshold typed into the slider reach the server, a second browser gets its own render worker, and closing
a page frees its worker."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from refu.pipeline import Reconstructor
from refu_viewer.app import ViewerApp, ViewerConfig
from refu_viewer.snapshot import CHROMIUM_ARGS, free_port, wait_for

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
playwright_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install playwright)")
if not Path(CHROMIUM).is_file():
    pytest.skip("Debian's chromium is not installed (apt-get install chromium)", allow_module_level=True)


def test_the_page_shows_the_reconstruction_and_talks_back(viewer_checkpoint, sample_factory, tmp_path):
    config = ViewerConfig(preview_height=16, full_height=32, still_after=0.1, cache_resolution=32,
                          grid_resolutions=("32",), grid_resolution="32")
    app = ViewerApp(Reconstructor.from_checkpoint(viewer_checkpoint), samples=[sample_factory()], port=free_port(),
                    config=config)
    try:
        with playwright_api.sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": 1100, "height": 700})
            page.goto(app.url)
            wait_for(lambda: app.worker_count() == 1, 30, "the browser's render worker")
            page.get_by_text("Reconstruct sample").click()
            wait_for(lambda: app.current is not None, 120, "the reconstruction")
            wait_for(lambda: any(f.rgb.shape[0] == 32 for f in app.last_frames.values()), 60, "a full frame")
            assert "/meshes/fused" in app.scene.names()
            page.wait_for_timeout(1500)  # let the GLB load and the canvas redraw
            shot = tmp_path / "viewer.png"
            page.screenshot(path=str(shot))
            import cv2

            pixels = cv2.imread(str(shot))[100:600, 100:700]  # the 3D view, left of the panel
            assert pixels.std() > 5.0, "the 3D view is blank"

            # A mesh toggled in the page reaches the server.
            box = page.get_by_label("initial mesh", exact=True)
            assert not box.is_checked()
            box.check()
            wait_for(lambda: app.panels.show_mesh["initial"].value, 10, "the toggle")
            wait_for(lambda: app.scene.handles["/meshes/initial"].visible, 10, "the mesh to show")

            # A threshold typed into the slider's box is extracted and sent.
            label = page.locator("label").filter(has_text=re.compile(r"^Threshold$"))
            slider = page.locator(f"[id='{label.get_attribute('for')}']")
            target = slider.locator("xpath=..").locator("input.mantine-NumberInput-input")
            target.fill("0.4")
            target.press("Enter")
            wait_for(lambda: abs(app.current.meshes["fused"].threshold - 0.4) < 1e-6, 60, "the re-extracted mesh")
            assert "tau = 0.40" in app.panels.threshold_status.content

            # A second browser gets its own worker and frames; closing a page frees its worker.
            second = browser.new_page(viewport={"width": 800, "height": 600})
            second.goto(app.url)
            wait_for(lambda: app.worker_count() == 2, 30, "the second browser's worker")
            wait_for(lambda: len(app.last_frames) == 2, 60, "frames in both browsers")
            page.close()
            wait_for(lambda: app.worker_count() == 1, 20, "the first worker to be freed")
            second.close()
            wait_for(lambda: app.worker_count() == 0, 20, "the second worker to be freed")
            # Nothing of a departed browser stays behind (see benchmarks/bench_soak.py for the memory).
            wait_for(lambda: not (app._loading or app._errors or app.last_frames), 10, "per-browser state to go")
            assert not app.server._websock_server._client_state_from_id
            browser.close()
    finally:
        app.close()
    assert np.isfinite(app.last_threshold_seconds)
