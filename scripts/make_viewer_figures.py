"""Remake the README's body-fit, body-edit, split-compare and distance screenshots of the viewer (docs/).

    python scripts/make_viewer_figures.py [--data data/demo/test] [--split auto|NAME|all] [--subject 0]
        [--sample heldout-subject_00001] [--only body_fit,body_edit,distance,compare_split] [--out docs]
        [--full-shots DIR]

Each picture is the real viewer (``refu_viewer.app.ViewerApp``, the bundled checkpoint by default, 128^3
meshes) in Debian's headless Chromium through Playwright (``refu_viewer.snapshot``: ``/usr/bin/chromium``
with ``--no-sandbox --enable-unsafe-swiftshader``, never a downloaded browser), driven through the app's own
panel handles, with the notifications (the "Software WebGL" notice among them) closed before each shot:

- ``docs/viewer_body_fit.png`` (README "Fixing a body fit", left): the bundled sample ``--sample``
  (default heldout-subject_00001) with its body estimated and fitted (its body.json is not used): the "body
  (used)" and "body (estimated)" meshes from the front, the "Body fit" folder with the fit overlay (blue used,
  orange before the fit, red MediaPipe landmarks) and the fit's energy terms.
- ``docs/viewer_body_edit.png`` (same section, right): two shots side by side of the same viewer. Left, an
  edit not yet re-run: joint upperarm01.R's y angle (back) set to 50 degrees; the edited body is the magenta
  mesh over the body used, and magenta in the overlay. Right, after "Re-run from body": the new fused mesh
  with the body it used (the edited one, white), the folder scrolled down to its sliders, Re-run and Undo.
- ``docs/viewer_distance.png`` (README "Ground truth of --data subjects"): subject ``--subject`` (default 0,
  the first by id) of ``--data``'s split (``--split auto``: the held-out "test" split when index.json lists
  subjects there, else "train", else every subject) reconstructed with its true body; the fused mesh coloured
  by its distance to the true surface, the "Ground truth" folder's scale bar and P2S / Chamfer / PSNR.
- ``docs/viewer_compare_split.png`` (README "Comparing two reconstructions"): that reconstruction pinned as
  B, then the same image reconstructed again with the body estimated and fitted as A; the live c' view split
  at 0.5 (A left of the red line, B right; meshes hidden) once the full-resolution (256-row) still frame of
  both has arrived, and the "Compare" folder. It then prints the Ground truth folder's P2S of A and B (the
  numbers of the README's caption).

``--only`` picks pictures (the body ones need no ``--data``); ``--full-shots DIR`` also writes the uncropped
page shots (to re-aim the crops below). On the shared 2-core machine (load average 7-13) all four took 5.0 min.
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import sys
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from any folder
    sys.path.insert(0, str(ROOT))

from refu_viewer import snapshot  # noqa: E402

FIGURES = ("body_fit", "body_edit", "distance", "compare_split")
EDIT_JOINT, EDIT_AXIS, EDIT_DEGREES = "upperarm01.R", 1, 50.0
"""The body-edit picture's edit: this joint's y angle (back), in degrees."""
BODY_VIEWPORT = (1100, 740)
BODY_FIT_CROP = (400, 0, 700, 725)
BODY_EDIT_CROP = (385, 0, 705, 725)
"""Crops (x, y, width, height) of the body pictures' page shots: the body meshes and the panel."""
DATA_VIEWPORT = (1280, 760)


@dataclass(frozen=True)
class FigureOptions:
    """What the figures are made from and where they go."""

    out: Path
    """Folder of the PNGs (docs/)."""
    figures: tuple[str, ...]
    """Which of :data:`FIGURES` to make."""
    data: Path
    """refu-synth (or scan) folder of the distance and split pictures."""
    split: str
    """Its split (``auto``: see :func:`refu_viewer.snapshot.data_split`)."""
    subject: int
    """Index of the subject in that split (sorted by id)."""
    sample: str
    """Bundled sample of the body pictures (``assets/samples/<name>``)."""
    ckpt: Path | None
    """Checkpoint (None: the bundled demo)."""
    resolution: str = "128"
    """Mesh grid resolution (cells per side)."""
    full_height: int = 256
    """Rows of the live view's exact frame (the split picture)."""
    timeout: float = 1200.0
    """Seconds to wait for each step."""
    chromium: str = "/usr/bin/chromium"
    full_shots: Path | None = None
    """Also write each uncropped page shot here (to re-aim the crops)."""


def parse_args(argv: list[str] | None = None) -> FigureOptions:
    """The options of the command line ``argv`` (None: ``sys.argv``)."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=ROOT / "docs", help="folder of the PNGs (default docs/)")
    p.add_argument("--only", default=",".join(FIGURES), help=f"comma-separated figures (default all: "
                   f"{','.join(FIGURES)})")
    p.add_argument("--data", type=Path, default=Path("data/demo/test"),
                   help="refu-synth folder of the distance and split pictures (default data/demo/test)")
    p.add_argument("--split", default="auto", help="its split: auto (test if it has subjects, else train), "
                   "a split name, or 'all'")
    p.add_argument("--subject", type=int, default=0, help="index of the subject in the split (default 0)")
    p.add_argument("--sample", default="heldout-subject_00001", help="bundled sample of the body pictures")
    p.add_argument("--ckpt", type=Path, default=None, help="checkpoint (default: the bundled demo)")
    p.add_argument("--resolution", default="128", help="mesh grid resolution (default 128)")
    p.add_argument("--timeout", type=float, default=1200.0, help="seconds to wait for each step (default 1200)")
    p.add_argument("--chromium", default=shutil.which("chromium") or "/usr/bin/chromium")
    p.add_argument("--full-shots", type=Path, default=None, help="also write the uncropped page shots here")
    args = p.parse_args(argv)
    figures = tuple(f.strip() for f in args.only.split(",") if f.strip())
    unknown = sorted(set(figures) - set(FIGURES))
    if unknown or not figures:
        p.error(f"--only: unknown figure(s) {', '.join(unknown) or '(none given)'}; choose from {', '.join(FIGURES)}")
    if args.subject < 0:
        p.error(f"--subject must be >= 0, got {args.subject}")
    if {"distance", "compare_split"} & set(figures) and not args.data.is_dir():
        p.error(f"--data {args.data}: no such folder (make one with refu-synth, or leave out distance and "
                f"compare_split with --only)")
    return FigureOptions(out=args.out, figures=figures, data=args.data, split=args.split, subject=args.subject,
                         sample=args.sample, ckpt=args.ckpt, resolution=args.resolution, timeout=args.timeout,
                         chromium=args.chromium, full_shots=args.full_shots)


# ---------------------------------------------------------------------------------------------- the viewer
@contextmanager
def viewer_page(reconstructor, sample, o: FigureOptions, size: tuple[int, int]):
    """A viewer of ``reconstructor`` offering ``sample``, opened in headless Chromium at ``size`` (W, H):
    yields ``(app, page)`` once the page's render worker is up; closes both."""
    from playwright.sync_api import sync_playwright

    from refu_viewer.app import ViewerApp, ViewerConfig

    config = ViewerConfig(full_height=o.full_height, grid_resolution=o.resolution, grid_resolutions=(o.resolution,))
    app = ViewerApp(reconstructor, samples=[sample], port=snapshot.free_port(), config=config)
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=o.chromium, args=snapshot.CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": size[0], "height": size[1]})
            page.on("crash", lambda _page: print("the Chromium page crashed", file=sys.stderr))
            page.goto(app.url)
            snapshot.wait_for(lambda: app.worker_count() == 1, 120, "the page to connect")
            yield app, page
            browser.close()
    finally:
        app.close()


def reconstruct(app, sample, timeout: float):
    """Reconstruct ``sample`` in ``app`` and wait until it is on screen; returns its ``Current`` record."""
    job = app.submit(sample)
    if not app.jobs.wait(job, timeout):
        raise TimeoutError(f"the reconstruction of {sample.name} took over {timeout:.0f} s")
    if app.current is None or app.current.number != job.number:
        raise RuntimeError(f"the reconstruction of {sample.name} failed: {app.panels.status.content}")
    return app.current


def show(app, *, meshes: tuple[str, ...] = (), body_used: bool = False, body_estimated: bool = False) -> None:
    """Show exactly these meshes and bodies (no wireframes, no source camera) from the front camera."""
    p = app.panels
    for name, box in p.show_mesh.items():
        box.value = name in meshes and not box.disabled
        p.show_wire[name].value = False
    p.show_body_optimised.value = body_used and not p.show_body_optimised.disabled
    p.show_body_estimated.value = body_estimated and not p.show_body_estimated.disabled
    p.show_source_camera.value = False
    app._camera_button(None, "front")


def settle(page, o: FigureOptions) -> None:
    """Let the meshes load and the panel settle before a shot."""
    page.wait_for_timeout(1500)
    snapshot.wait_for_still_page(page, o.timeout, interval=1.5)


def shot(page, o: FigureOptions, name: str, crop: tuple[int, int, int, int] | None = None):
    """The page as ``(H, W, 3)`` BGR with the notifications closed, cut to ``crop`` (x, y, width, height in
    page pixels); the uncropped shot also goes to ``o.full_shots/name`` when asked."""
    picture = snapshot.page_picture(page)
    if o.full_shots is not None:
        write_png(picture, o.full_shots / name)
    if crop is None:
        return picture
    x, y, w, h = crop
    if x + w > picture.shape[1] or y + h > picture.shape[0]:
        raise ValueError(f"crop {crop} is outside the {picture.shape[1]}x{picture.shape[0]} page")
    return picture[y:y + h, x:x + w]


def write_png(picture, path: Path) -> None:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), picture, [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise OSError(f"could not write {path}")
    print(f"wrote {path} ({picture.shape[1]}x{picture.shape[0]}, {path.stat().st_size / 1024:.0f} KiB)")


# ---------------------------------------------------------------------------------------------- figures
def body_figures(reconstructor, o: FigureOptions) -> None:
    """viewer_body_fit.png and viewer_body_edit.png from the bundled sample ``o.sample``, its body estimated."""
    import cv2

    from refu_viewer.cli import SAMPLES
    from refu_viewer.samples import Sample

    folder = SAMPLES / o.sample
    if not (folder / "image.png").is_file():
        raise FileNotFoundError(f"--sample {o.sample}: no {folder / 'image.png'}")
    mask = folder / "mask.png"
    sample = Sample(name=o.sample, image=folder / "image.png", mask=mask if mask.is_file() else None, body=None)
    with viewer_page(reconstructor, sample, o, BODY_VIEWPORT) as (app, page):
        app.panels.live.value = False  # the body pictures show meshes over a white page
        first = reconstruct(app, sample, o.timeout)
        app.body.preview.wait(app.body.preview.generation, o.timeout)  # the fit overlay is drawn
        show(app, body_used=True, body_estimated=True)
        snapshot.toggle_folders(page, "Input", "Meshes", "Live view", "Body fit")
        snapshot.scroll_panel_to(page, "Body fit")  # the overlay and the energy terms below it
        settle(page, o)
        if "body_fit" in o.figures:
            write_png(shot(page, o, "body_fit.png", BODY_FIT_CROP),
                      o.out / "viewer_body_fit.png")
        if "body_edit" not in o.figures:
            return
        body = app.body
        body.joint.value = EDIT_JOINT  # the angle sliders follow the joint
        body.angles[EDIT_AXIS].value = EDIT_DEGREES
        snapshot.wait_for(lambda: body._edited_handle is not None, o.timeout, "the edited body's preview")
        body.preview.wait(body.preview.generation, o.timeout)
        show(app, body_used=True)
        snapshot.scroll_panel_to(page, "Body fit")
        settle(page, o)
        before = shot(page, o, "body_edit_before.png", BODY_EDIT_CROP)
        body.submit_rerun()
        snapshot.wait_for(lambda: app.current.number > first.number, o.timeout, "the re-run from the edited body")
        body.preview.wait(body.preview.generation, o.timeout)
        show(app, meshes=("fused",), body_used=True)  # the new fused mesh and the edited body it used
        snapshot.scroll_panel_to(page, "Undo", block="end")
        settle(page, o)
        after = shot(page, o, "body_edit_after.png", BODY_EDIT_CROP)
        write_png(cv2.hconcat([before, after]), o.out / "viewer_body_edit.png")


def data_figures(reconstructor, o: FigureOptions) -> None:
    """viewer_distance.png and viewer_compare_split.png from subject ``o.subject`` of ``o.data``."""
    from refu_viewer.samples import dataset_samples
    from refu_viewer.truth import DISTANCE_MODE

    split = None if o.split == "all" else snapshot.data_split(o.data, o.split)
    subjects = dataset_samples(o.data, reconstructor.preset, count=o.subject + 1, split=split)
    if len(subjects) <= o.subject:
        raise ValueError(f"--subject {o.subject}: {o.data} (split {split!r}) has {len(subjects)} subject(s)")
    given = subjects[o.subject]  # its true body
    print(f"data pictures: {given.name} (split {split!r}, subject {o.subject})")
    with viewer_page(reconstructor, given, o, DATA_VIEWPORT) as (app, page):
        app.panels.live.value = False
        first = reconstruct(app, given, o.timeout)
        show(app, meshes=("fused",))
        app.panels.colour_mode.value = DISTANCE_MODE
        if not app.truth.wait_idle(o.timeout) or "P2S" not in app.truth.panel.metrics.content:
            raise RuntimeError(f"no metrics for {given.name}: {app.truth.panel.metrics.content}")
        snapshot.toggle_folders(page, "Input", "Live view", "Ground truth")
        snapshot.scroll_panel_to(page, "P2S cm", block="end", tag="table")  # the metrics' last row at the bottom
        settle(page, o)
        if "distance" in o.figures:
            write_png(shot(page, o, "distance.png"), o.out / "viewer_distance.png")
        if "compare_split" not in o.figures:
            return
        app.pin_b()
        estimated = dataclasses.replace(given, name=f"{given.name} (body estimated)", body=None)
        reconstruct(app, estimated, o.timeout)
        assert app.compare.b is first
        app.panels.colour_mode.value = "colour"
        show(app)
        app.compare.panel.mode.value = "split"
        app.compare.panel.split.value = 0.5
        snapshot.toggle_folders(page, "Ground truth", "Live view", "Compare")
        app.last_frames.clear()
        app.panels.live_mode.value = "c'"
        app.panels.live.value = True
        snapshot.wait_for(lambda: any(" | " in f.renderer and f.rgb.shape[0] == o.full_height
                                      for f in app.last_frames.values()), o.timeout, "the full A | B frame")
        snapshot.scroll_panel_to(page, "meshes at tau", block="end", tag="p")  # B's status line at the bottom
        settle(page, o)
        write_png(shot(page, o, "compare_split.png"), o.out / "viewer_compare_split.png")
        if app.truth.wait_idle(o.timeout):  # the numbers of the README's caption, as the panel shows them
            for label, rows in app.truth.last_tables.items():
                print(f"{label}: " + ", ".join(f"{r['stage']} P2S {r['p2s_cm']:.2f} cm" for r in rows))


def main(argv: list[str] | None = None) -> int:
    o = parse_args(argv)
    from refu.pipeline import Reconstructor
    from refu_viewer.cli import DEMO_CHECKPOINT

    reconstructor = Reconstructor.from_checkpoint(o.ckpt or DEMO_CHECKPOINT)
    if {"body_fit", "body_edit"} & set(o.figures):
        body_figures(reconstructor, o)
    if {"distance", "compare_split"} & set(o.figures):
        data_figures(reconstructor, o)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
