"""Viewer soak: browsers connect, reconstruct and close, cycle after cycle; the viewer's memory per cycle.

    python benchmarks/bench_soak.py [--cycles 50] [--browsers 8] [--ckpt PATH] [--resolution 64]
                                    [--warmup 2] [--no-trim] [--csv soak.csv]

The viewer (``ViewerApp``, bundled demo checkpoint and samples unless ``--ckpt``) runs in this process;
headless Chromium (Debian's, through Playwright) runs the browsers. Each cycle opens ``--browsers`` pages
(each in its own browser context), waits until every one has its render worker and a frame, clicks
"Reconstruct sample" in the first (cycling through the samples), waits for the reconstruction to land and
reach every page, closes the pages and waits until every worker and the background cache build are gone
(so it measures the viewer at rest). Then it prints, per cycle, the
process's resident memory (VmRSS), Python's live object count, threads, the broadcast-buffer message
count and what the viewer keeps per browser (workers, loading/error notifications, last frames) - what
would grow if disconnected browsers leaked.

The verdict compares RSS after ``--warmup`` cycles with the last cycle: within +200 MB passes.
``--no-trim`` turns off the viewer's ``malloc_trim`` after a browser leaves (to see glibc's retention).
Defaults (5 cycles of 2 browsers at grid 64) take a few minutes on 2 cores.

Measured (2 shared cores, bundled demo checkpoint, grid 64, 4 browsers a cycle): 50 cycles at rest
890-1098 MB, cycle 2 -> 50: 897 -> 1061 MB (+164 MB, PASS), a slow drift of ~2-3 MB a cycle with the
Python objects flat (cycles 2-10 average 926 MB, 41-50 1036 MB). An earlier 25-cycle run: at rest
883-970 MB, cycle 2 -> 25: 962 -> 931 MB (PASS); with ``--no-trim`` 8 cycles 1217 -> 1528 MB, rising then
levelling as the issue saw. 8 browsers a cycle: 8 cycles 1044-1168 MB (cycle 2 -> 8: +48 MB); without
the trim (measured before it waited for rest) 1859 -> 2421 -> 2294 MB in 3 cycles. Live Python objects (~390.6 k, +1 a cycle), threads (9), the broadcast buffer
(99 messages) and the per-browser state (0 after each cycle) stay flat in both: the growth was glibc
keeping freed memory in its per-thread arenas, not a leak.
"""

from __future__ import annotations

import argparse
import gc
import os
import shutil
import sys
import threading
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"


def rss_mb() -> float:
    """This process's resident set size in MB (``/proc/self/status``)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def viewer_state(app) -> dict[str, int]:
    """What the viewer and Viser hold that could grow with browsers come and gone."""
    buffer = app.server._websock_server._broadcast_buffer
    with app._lock:
        kept = {"workers": len(app._workers), "loading": len(app._loading), "errors": len(app._errors),
                "frames": len(app.last_frames)}
    return {"threads": threading.active_count(), "buffer": len(buffer.message_from_id),
            "viser_clients": len(app.server._websock_server._client_state_from_id), **kept}


def one_cycle(app, browser, *, cycle: int, browsers: int, samples: list[str], timeout: float) -> float:
    """Open, reconstruct, close; returns the reconstruction's seconds."""
    from refu_viewer.snapshot import wait_for

    contexts = [browser.new_context(viewport={"width": 1000, "height": 700}) for _ in range(browsers)]
    pages = [c.new_page() for c in contexts]
    for page in pages:
        page.goto(app.url, timeout=1000 * timeout)
    wait_for(lambda: app.worker_count() == browsers, timeout, f"{browsers} browsers to connect")
    before = -1 if app.current is None else app.current.number
    name = samples[cycle % len(samples)]
    app.panels.samples.value = name
    t0 = time.perf_counter()
    pages[0].get_by_text("Reconstruct sample").click(timeout=1000 * timeout)  # 8 pages on 2 cores are slow
    wait_for(lambda: app.current is not None and app.current.number > before and app.jobs.running is None,
             timeout, f"the reconstruction of {name}")
    seconds = time.perf_counter() - t0
    wait_for(lambda: len(app.last_frames) == browsers, timeout, "a frame in every browser")
    for context in contexts:
        context.close()
    wait_for(lambda: app.worker_count() == 0, timeout, "every worker to close")
    # Measure at rest: the cache build of the landed reconstruction and the closing workers finished.
    wait_for(lambda: not any(t.name == "cache" or t.name.startswith("render-") for t in threading.enumerate()),
             timeout, "the cache build and the render workers to finish")
    return seconds


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cycles", type=int, default=5)
    parser.add_argument("--browsers", type=int, default=2)
    parser.add_argument("--ckpt", type=Path, default=None, help="checkpoint (default: the bundled demo)")
    parser.add_argument("--resolution", default="64", help="grid resolution of the reconstructions (default 64)")
    parser.add_argument("--warmup", type=int, default=2, help="cycles before the RSS baseline (default 2)")
    parser.add_argument("--no-trim", action="store_true", help="no malloc_trim when a browser leaves")
    parser.add_argument("--timeout", type=float, default=600.0, help="seconds to wait for each step")
    parser.add_argument("--csv", type=Path, default=None, help="also write the per-cycle rows here")
    args = parser.parse_args(argv)

    from playwright.sync_api import sync_playwright

    from refu.pipeline import Reconstructor
    from refu_viewer import app as app_module
    from refu_viewer.app import ViewerApp, ViewerConfig
    from refu_viewer.cli import DEMO_CHECKPOINT, SAMPLES
    from refu_viewer.samples import bundled_samples
    from refu_viewer.snapshot import CHROMIUM_ARGS, free_port

    if args.no_trim:
        app_module.release_memory = lambda: None
    samples = bundled_samples(SAMPLES)
    config = ViewerConfig(grid_resolutions=(args.resolution,), grid_resolution=args.resolution,
                          full_height=128, preview_height=48)
    app = ViewerApp(Reconstructor.from_checkpoint(args.ckpt or DEMO_CHECKPOINT), samples=samples,
                    port=free_port(), config=config)
    rows, header = [], "cycle,rss_mb,objects,recon_s,threads,buffer,viser_clients,workers,loading,errors,frames"
    print(f"# {args.cycles} cycles x {args.browsers} browsers, grid {args.resolution}, trim {not args.no_trim}; "
          f"start RSS {rss_mb():.0f} MB", flush=True)
    print(header, flush=True)
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            for cycle in range(1, args.cycles + 1):
                seconds = one_cycle(app, browser, cycle=cycle, browsers=args.browsers,
                                    samples=[s.name for s in samples], timeout=args.timeout)
                time.sleep(1.0)  # let Viser finish each connection's teardown
                gc.collect()
                state = viewer_state(app)
                row = [cycle, round(rss_mb(), 1), len(gc.get_objects()), round(seconds, 1), *state.values()]
                rows.append(row)
                print(",".join(str(v) for v in row), flush=True)
            browser.close()
    finally:
        app.close()
    if args.csv is not None:
        args.csv.write_text(header + "\n" + "\n".join(",".join(str(v) for v in r) for r in rows) + "\n")
    if len(rows) > args.warmup:
        base, last, peak = rows[args.warmup - 1][1] if args.warmup else rows[0][1], rows[-1][1], max(r[1] for r in rows)
        growth = last - base
        print(f"# RSS after warm-up (cycle {max(args.warmup, 1)}) {base:.0f} MB, last {last:.0f} MB "
              f"({growth:+.0f} MB), peak {peak:.0f} MB: {'PASS' if growth <= 200 else 'FAIL'} (limit +200 MB)")
        return 0 if growth <= 200 else 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
