"""Screenshots of the viewer in headless Chromium, for the README and for checking what a browser shows.

``python -m refu_viewer.snapshot [--ckpt PATH] [--data DIR] --out docs/viewer.png`` starts the
viewer on a free local port (default: the bundled checkpoint and the first bundled sample), opens it in
Debian's Chromium through Playwright (never a downloaded browser: ``--chromium`` names the executable),
reconstructs the sample, applies the requested view (meshes
shown, colour mode, render mode, camera, folders toggled) and saves a PNG of the page once the exact
full-resolution frame has arrived. Chromium renders WebGL in software here (SwiftShader), so the page
shows a "Software WebGL" notice, which is closed before the picture is taken.

The page helpers (:func:`page_picture`, :func:`wait_for_still_page`, :func:`toggle_folders`,
:func:`scroll_panel_to`) and :func:`data_split` also drive ``scripts/make_viewer_figures.py``, which remakes
the README's body-fit, body-edit, split-compare and distance pictures.
"""

from __future__ import annotations

import argparse
import shutil
import socket
import time
from pathlib import Path

CHROMIUM_ARGS = ["--no-sandbox", "--enable-unsafe-swiftshader"]


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(predicate, timeout: float, what: str, *, interval: float = 0.2) -> None:
    """Poll ``predicate`` until it is true; raise ``TimeoutError`` naming ``what`` after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(interval)
    raise TimeoutError(f"timed out after {timeout:.0f} s waiting for {what}")


def close_notifications(page, *, rounds: int = 5) -> None:
    """Close the page's notifications (the software-WebGL notice among them), looking again until none is
    left (up to ``rounds`` times: on a loaded machine a click can time out and leave the notice in the
    picture). A notification may close itself between being listed and being clicked; that one is skipped.
    None left means none twice, half a second apart: a notice can arrive just after a look that found none
    (the software-WebGL one once stayed in the README's viewer_gamma.png that way)."""
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    buttons = page.locator("button.mantine-Notification-closeButton")
    for _ in range(rounds):
        if buttons.count() == 0:
            page.wait_for_timeout(500)
            if buttons.count() == 0:
                break
        for close in buttons.all():
            try:
                close.click(timeout=5000)
            except PlaywrightTimeout:
                pass
        page.wait_for_timeout(500)


def save_page(page, out: Path) -> None:
    """Close the page's notifications (:func:`close_notifications`) and save it as PNG ``out``."""
    close_notifications(page)
    out.parent.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(out))


def page_picture(page, *, clip: dict | None = None):
    """Close the page's notifications as :func:`save_page` does and return the page (or its ``clip``: a
    Playwright clip dict, CSS pixels ``x, y, width, height``) as a ``(H, W, 3)`` uint8 BGR array."""
    import cv2
    import numpy as np

    close_notifications(page)
    data = page.screenshot(clip=clip) if clip is not None else page.screenshot()
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)


def wait_for_still_page(page, timeout: float, *, interval: float = 1.0, clip: dict | None = None) -> None:
    """Wait until two screenshots of the page (or its ``clip``) ``interval`` s apart are equal: meshes
    (GLB) have loaded, images and the panel's layout settled. Raises ``TimeoutError`` after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    last = None
    while time.monotonic() < deadline:
        shot = page.screenshot(clip=clip) if clip is not None else page.screenshot()
        if shot == last:
            return
        last = shot
        page.wait_for_timeout(interval * 1000)
    raise TimeoutError(f"the page was still changing after {timeout:.0f} s")


def toggle_folders(page, *names: str, timeout: float = 120.0) -> None:
    """Click the panel folders titled ``names`` (open a closed one, close an open one), wherever they sit in
    the panel's scroll box (a dispatched click needs no scrolling); waits up to ``timeout`` s for each."""
    for name in names:
        page.get_by_text(name, exact=True).first.dispatch_event("click", timeout=timeout * 1000)
    page.wait_for_timeout(800)  # the folders' open/close animation


def scroll_panel_to(page, text: str, *, block: str = "start", tag: str | None = None, timeout: float = 120.0) -> None:
    """Scroll the panel so the first element whose text is exactly ``text`` (with ``tag``: the last ``tag``
    element containing ``text``, e.g. a table) sits at its top (``block="start"``) or bottom (``"end"``)."""
    found = page.get_by_text(text, exact=True).first if tag is None else page.locator(tag).filter(has_text=text).last
    found.evaluate(f"e => e.scrollIntoView({{block: '{block}'}})", timeout=timeout * 1000)
    page.wait_for_timeout(500)


def data_split(root: str | Path, wanted: str = "auto") -> str | None:
    """The split of the data folder ``root`` to take subjects from: ``wanted`` itself, or for ``"auto"`` the
    held-out ``"test"`` split when its ``index.json`` lists subjects there, else ``"train"`` when it lists
    some there, else None (every subject; a folder without splits)."""
    import json

    if wanted != "auto":
        return wanted
    index = Path(root) / "index.json"
    splits = json.loads(index.read_text()).get("splits", {}) if index.is_file() else {}
    for name in ("test", "train"):
        if splits.get(name):
            return name
    return None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m refu_viewer.snapshot", description=__doc__.split("\n\n")[0])
    parser.add_argument("--ckpt", type=Path, default=None, help="checkpoint to load (default: the bundled demo)")
    parser.add_argument("--data", type=Path, default=None, help="data folder whose --subject is reconstructed "
                        "(default: the first bundled sample, assets/samples/)")
    parser.add_argument("--subject", type=int, default=0, help="which of its subjects (default 0)")
    parser.add_argument("--out", type=Path, required=True, help="PNG to write")
    parser.add_argument("--resolution", default="128", help="grid resolution (default 128)")
    parser.add_argument("--meshes", default="initial", help="comma-separated meshes to show (default initial)")
    parser.add_argument("--wireframes", default="", help="comma-separated meshes to show as wireframes")
    parser.add_argument("--warp-lines", type=int, default=0, help="show this many 3D warp segments (default 0)")
    parser.add_argument("--colour", default="colour", help="mesh colour mode (default colour)")
    parser.add_argument("--render", default="c'", help="live-view render mode (default c')")
    parser.add_argument("--camera", default="front", choices=("front", "side", "back"))
    parser.add_argument("--yaw", type=float, default=None, help="orbit the camera to this yaw instead (degrees)")
    parser.add_argument("--toggle", default="", help="comma-separated panel folders to open or close by a click "
                        "(e.g. Input,Warp: closes Input, opens Warp)")
    parser.add_argument("--live", action=argparse.BooleanOptionalAction, default=True, help="live background")
    parser.add_argument("--full-height", type=int, default=256, help="rows of the exact frame (default 256)")
    parser.add_argument("--size", default="1280x800", help="browser viewport WxH (default 1280x800)")
    parser.add_argument("--chromium", default=shutil.which("chromium") or "/usr/bin/chromium")
    parser.add_argument("--timeout", type=float, default=1200.0, help="seconds to wait for each step")
    parser.add_argument("--url", default=None, help="photograph an already running refu-view at this URL instead "
                        "(after --wait seconds), as a user's browser sees it")
    parser.add_argument("--wait", type=float, default=120.0, help="seconds to wait with --url (default 120)")
    return parser


def _photograph_url(args: argparse.Namespace) -> None:
    """Photograph an already running viewer at ``args.url``."""
    from playwright.sync_api import sync_playwright

    width, height = (int(v) for v in args.size.split("x"))
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=args.chromium, args=CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": width, "height": height})
        page.goto(args.url)
        page.wait_for_timeout(args.wait * 1000)
        save_page(page, args.out)
        browser.close()


def _load_sample(args: argparse.Namespace, parser: argparse.ArgumentParser):
    """The reconstructor of ``args.ckpt`` and the sample to reconstruct."""
    from refu.pipeline import Reconstructor
    from refu_viewer.cli import DEMO_CHECKPOINT, SAMPLES
    from refu_viewer.samples import bundled_samples, dataset_samples

    reconstructor = Reconstructor.from_checkpoint(args.ckpt or DEMO_CHECKPOINT)
    if args.data is not None:
        sample = dataset_samples(args.data, reconstructor.preset, count=args.subject + 1)[args.subject]
    else:
        bundled = bundled_samples(SAMPLES)
        if not bundled:
            parser.error(f"no bundled samples in {SAMPLES}; pass --data")
        sample = bundled[min(args.subject, len(bundled) - 1)]
    return reconstructor, sample


def _set_up_view(app, page, args: argparse.Namespace) -> None:
    """Reconstruct the app's sample and set the panel and the camera as ``args`` say."""
    from refu.cameras import Camera
    from refu_viewer.camera import view_of_camera

    p = app.panels
    p.live.value = args.live
    p.live_mode.value = args.render
    sample = next(iter(app.samples.values()))
    job = app.submit(sample)
    if not app.jobs.wait(job, args.timeout):
        raise TimeoutError(f"the reconstruction took over {args.timeout:.0f} s")
    if app.current is None or app.current.number != job.number:
        raise RuntimeError(f"the reconstruction failed: {app.panels.status.content}")
    shown = {m.strip() for m in args.meshes.split(",") if m.strip()}
    wires = {m.strip() for m in args.wireframes.split(",") if m.strip()}
    for name, box in p.show_mesh.items():
        box.value = name in shown and not box.disabled
        p.show_wire[name].value = name in wires and not p.show_wire[name].disabled
    if args.warp_lines:
        p.warp_density.value = args.warp_lines
        p.show_warp_lines.value = True
    p.colour_mode.value = args.colour
    client = next(iter(app.server.get_clients().values()))
    if args.yaw is not None:
        cam = Camera(yaw=args.yaw, pitch=10.0, distance=app.current.rec.inputs.camera.distance, half_extent=1.15)
        view = view_of_camera(cam)
        client.camera.fov = view.fov
        client.camera.position = view.position
        client.camera.look_at = (0.0, 0.0, 0.0)
    else:
        app._camera_button(client, args.camera)
    for folder in (f.strip() for f in args.toggle.split(",") if f.strip()):
        page.get_by_text(folder, exact=True).first.click()


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.url is not None:
        _photograph_url(args)
        print(f"wrote {args.out}")
        return 0

    from playwright.sync_api import sync_playwright

    from refu_viewer.app import ViewerApp, ViewerConfig

    reconstructor, sample = _load_sample(args, parser)
    config = ViewerConfig(full_height=args.full_height, grid_resolution=str(args.resolution),
                          grid_resolutions=(str(args.resolution),))
    app = ViewerApp(reconstructor, samples=[sample], port=free_port(), config=config)
    width, height = (int(v) for v in args.size.split("x"))
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=args.chromium, args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": width, "height": height})
            page.goto(app.url)
            wait_for(lambda: app.worker_count() == 1, 60, "the page to connect")
            _set_up_view(app, page, args)
            app.last_frames.clear()
            if args.live:
                wait_for(lambda: any(f.rgb.shape[0] == args.full_height for f in app.last_frames.values()),
                         args.timeout, "the full-resolution frame")
            page.wait_for_timeout(2000)
            save_page(page, args.out)
            browser.close()
    finally:
        app.close()
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
