"""The access checks seen from headless Chromium: a page served from another local port cannot open the
viewer's WebSocket while the viewer's own page can, and with a token the page loads only through the URL
that carries it (which then drops the token from the address bar and keeps working through its cookie)."""

from __future__ import annotations

import shutil
import threading
from functools import partial
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest
import viser

from refu.pipeline import Reconstructor
from refu_viewer.app import ViewerApp, ViewerConfig
from refu_viewer.snapshot import CHROMIUM_ARGS, free_port, wait_for

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
playwright_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install playwright)")
if not Path(CHROMIUM).is_file():
    pytest.skip("Debian's chromium is not installed (apt-get install chromium)", allow_module_level=True)

PROBE = """async (url) => {
    return await new Promise((resolve) => {
        const ws = new WebSocket(url, ["viser-v%s"]);
        ws.binaryType = "arraybuffer";
        let bytes = 0;
        ws.onmessage = (e) => { bytes += e.data.byteLength || e.data.length || 0; };
        ws.onopen = () => setTimeout(() => { ws.close(); resolve("open " + bytes); }, 1500);
        ws.onerror = () => resolve("error " + bytes);
        setTimeout(() => resolve("timeout " + bytes), 10000);
    });
}""" % viser.__version__


@pytest.fixture()
def viewer(viewer_checkpoint, sample_factory, request):
    config = ViewerConfig(preview_height=16, full_height=32, cache_resolution=32, grid_resolutions=("32",),
                          grid_resolution="32")
    app = ViewerApp(Reconstructor.from_checkpoint(viewer_checkpoint), samples=[sample_factory()], port=free_port(),
                    config=config, require_token=getattr(request, "param", None))
    yield app
    app.close()


@pytest.fixture()
def other_site(tmp_path):
    """A plain web server on another local port (a page of another origin), and its URL."""
    (tmp_path / "index.html").write_text("<html><body>another site</body></html>")
    server = ThreadingHTTPServer(("127.0.0.1", free_port()), partial(SimpleHTTPRequestHandler, directory=tmp_path))
    threading.Thread(target=server.serve_forever, daemon=True).start()
    yield f"http://127.0.0.1:{server.server_address[1]}/"
    server.shutdown()


@pytest.fixture()
def browser():
    with playwright_api.sync_playwright() as pw:
        chromium = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield chromium
        chromium.close()


def test_a_page_on_another_origin_cannot_open_the_viewers_websocket(viewer, other_site, browser):
    ws_url = f"ws://127.0.0.1:{viewer.port}"
    foreign = browser.new_page()
    foreign.goto(other_site)
    assert foreign.evaluate(PROBE, ws_url) == "error 0"
    foreign.close()

    own = browser.new_page()
    own.goto(viewer.url)
    wait_for(lambda: viewer.worker_count() == 1, 30, "the viewer page's own connection")
    result = own.evaluate(PROBE, ws_url)  # the same script, from the viewer's page: allowed
    assert result.startswith("open ") and int(result.split()[1]) > 0, result


@pytest.mark.parametrize("viewer", [True], indirect=True)
def test_with_a_token_the_page_loads_only_through_the_printed_url(viewer, browser, other_site):
    assert viewer.token and viewer.url.endswith(f"/?token={viewer.token}")
    page = browser.new_page()
    refused = page.goto(f"http://127.0.0.1:{viewer.port}/")
    assert refused.status == 403 and "token" in page.content()
    loaded = page.goto(viewer.url)
    assert loaded.status == 200 and "token" not in page.url  # redirected to the bare URL, cookie set
    wait_for(lambda: viewer.worker_count() == 1, 30, "the page's connection through the cookie")
    page.reload()  # the cookie keeps working without the token in the URL
    wait_for(lambda: viewer.worker_count() == 1, 30, "the reloaded page's connection")
    page.close()
    wait_for(lambda: viewer.worker_count() == 0, 30, "the page to go")
    other = browser.new_context().new_page()  # another browser profile: no cookie
    assert other.goto(f"http://127.0.0.1:{viewer.port}/").status == 403
    # The printed link followed from another site's page (a chat, a notebook): localhost is another site.
    other.goto(other_site.replace("127.0.0.1", "localhost"))
    other.set_content(f'<a id="go" href="{viewer.url}">viewer</a>')
    other.click("#go")
    wait_for(lambda: viewer.worker_count() == 1, 30, "the connection of the page opened by the link")
