"""``refu-view``: serve the Viser debug viewer for a checkpoint in the browser.

``refu-view`` alone opens the bundled demo checkpoint (``assets/demo.safetensors``) and the bundled samples
(``assets/samples/``); ``refu-view --ckpt PATH [--image IMG [--mask M] [--body B]] [--data DIR]`` opens
another checkpoint with an image of your own and/or subjects of a training-data folder; ``--ckpt-b PATH`` adds a
second checkpoint that reconstructs every input again as B of the Compare folder. The server binds
to 127.0.0.1 unless ``--host`` says otherwise (``0.0.0.0`` shares it with the network, with a warning and an
access token in the URL) and prints the URL it actually serves: Viser moves to the next port when the asked
one is taken. Every request's Host and Origin are checked (:mod:`refu_viewer.access`). SIGTERM stops it
like Ctrl-C: the uploads folder goes with it. SIGUSR1 prints every thread's stack to stderr (for a viewer that
seems stuck) and leaves it running.
"""

from __future__ import annotations

import argparse
import faulthandler
import os
import shutil
import signal
import sys
import threading
import time
from pathlib import Path

# The viewer runs a render worker per browser and a reconstruction worker on a few cores. With OpenMP's
# default (active) wait policy torch's idle threads spin while the other workers need the cores: a 128^2
# cached frame took 1357 ms on 2 threads against 39 ms with passive waiting (measured on 2 cores). Set
# before torch is first imported (it is imported lazily, in main).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

ASSETS = Path(__file__).resolve().parent.parent / "assets"
"""The repository's assets folder (present in a source checkout / editable install)."""
DEMO_CHECKPOINT = ASSETS / "demo.safetensors"
SAMPLES = ASSETS / "samples"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="refu-view", description="Serve the Viser debug viewer of a refu "
                                     "checkpoint in the browser (default: the bundled demo checkpoint and samples).")
    parser.add_argument("--ckpt", type=Path, default=None,
                        help=f"checkpoint (.safetensors) to load; default: the bundled {DEMO_CHECKPOINT.name}")
    parser.add_argument("--ckpt-b", type=Path, default=None,
                        help="a second checkpoint (e.g. an ablation): it reconstructs each input again as B, "
                             "compared with A in the Compare folder (split view or side by side)")
    parser.add_argument("--image", type=Path, default=None, help="an image to reconstruct (PNG/JPEG/WebP)")
    parser.add_argument("--mask", type=Path, default=None, help="its foreground mask (default: alpha or segmentation)")
    parser.add_argument("--body", type=Path, default=None,
                        help="its body parameters (refu.body/1 JSON, or an SMPL/SMPL-X fit .npz/.pkl/.json)")
    parser.add_argument("--smpl-dir", type=Path, default=None,
                        help="folder of the licensed SMPL/SMPL-X model files (default: $REFU_SMPL_DIR, else "
                             "~/.cache/refu/smpl)")
    parser.add_argument("--data", type=Path, default=None,
                        help="a refu-synth/scan data folder: its first subjects join the samples (source view)")
    parser.add_argument("--data-count", type=int, default=4, help="how many subjects of --data to offer (default 4)")
    parser.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1; 0.0.0.0: every "
                        "network interface; any address but loopback needs the access token printed in the URL)")
    parser.add_argument("--allow-host", action="append", default=[], metavar="NAME",
                        help="another name browsers use for this machine (a DNS name, a proxy's Host); repeatable")
    parser.add_argument("--require-token", action="store_true",
                        help="require the access token on a loopback address too (other users of this machine)")
    parser.add_argument("--port", type=int, default=8080, help="port to serve (default 8080; the next free one if taken)")
    parser.add_argument("--device", default="cpu", help="torch device of the networks (default cpu)")
    parser.add_argument("--resolution", choices=("64", "128", "256"), default="128",
                        help="occupancy-grid resolution of the meshes at start (default 128; changeable in the panel)")
    parser.add_argument("--preview-height", type=int, default=64, help="rows of the live view while the camera moves (default 64)")
    parser.add_argument("--full-height", type=int, default=256, help="rows of the live view once the camera is still (default 256)")
    parser.add_argument("--no-start", action="store_true", help="do not reconstruct the first sample at start-up")
    return parser


STOP_GRACE = 30.0
"""Seconds the console script allows from Ctrl-C / SIGTERM to the end of the process (:func:`run`)."""


def run() -> None:
    """The ``refu-view`` console script and ``python -m refu_viewer``: :func:`main`, whose stop is bounded by
    :data:`STOP_GRACE` (a service manager's SIGTERM must end the process even if a library thread would hold
    the interpreter open)."""
    raise SystemExit(main(stop_grace=STOP_GRACE))


def main(argv: list[str] | None = None, *, stop_grace: float | None = None) -> int:
    """``refu-view``; the exit status. ``stop_grace``: once stopping begins, a watchdog thread ends the process
    after that many seconds, uploads removed and every thread's stack printed (None: no watchdog; in-process
    callers such as tests keep their interpreter)."""
    args = build_parser().parse_args(argv)
    ckpt = args.ckpt
    if ckpt is None:
        if not DEMO_CHECKPOINT.is_file():
            print(f"refu-view: no bundled demo checkpoint at {DEMO_CHECKPOINT}; pass one with --ckpt PATH "
                  f"(e.g. refu-view --ckpt runs/demo_initial/initial.safetensors --data data/synth_demo)",
                  file=sys.stderr)
            return 2
        ckpt = DEMO_CHECKPOINT
    if not Path(ckpt).is_file():
        print(f"refu-view: --ckpt {ckpt}: no such file", file=sys.stderr)
        return 2
    if args.ckpt_b is not None and not args.ckpt_b.is_file():
        print(f"refu-view: --ckpt-b {args.ckpt_b}: no such file", file=sys.stderr)
        return 2

    from refu.checkpoint import CheckpointError
    from refu.pipeline import ReconstructionError, Reconstructor
    from refu_viewer.app import ViewerApp, ViewerConfig
    from refu_viewer.samples import bundled_samples, dataset_samples, file_sample

    try:
        reconstructor = Reconstructor.from_checkpoint(ckpt, device=args.device)
        reconstructor_b = (None if args.ckpt_b is None else
                           Reconstructor.from_checkpoint(args.ckpt_b, device=args.device))
    except (CheckpointError, ReconstructionError) as err:
        print(f"refu-view: {err}", file=sys.stderr)
        return 2
    samples = []
    try:
        if args.image is not None:
            samples.append(file_sample(args.image, mask=args.mask, body=args.body))
        elif args.mask is not None or args.body is not None:
            print("refu-view: --mask and --body go with --image", file=sys.stderr)
            return 2
        if args.data is not None:
            samples += dataset_samples(args.data, reconstructor.preset, count=args.data_count)
    except (FileNotFoundError, ValueError) as err:
        print(f"refu-view: {err}", file=sys.stderr)
        return 2
    samples += bundled_samples(SAMPLES)
    warning = exposure_warning(args.host)
    if warning is not None:
        print(warning, file=sys.stderr)
    if args.smpl_dir is not None and not args.smpl_dir.is_dir():
        print(f"refu-view: --smpl-dir {args.smpl_dir}: no such folder", file=sys.stderr)
        return 2
    config = ViewerConfig(preview_height=args.preview_height, full_height=args.full_height,
                          grid_resolution=args.resolution,
                          smpl_dir=None if args.smpl_dir is None else str(args.smpl_dir))
    try:
        app = ViewerApp(reconstructor, samples=samples, host=args.host, port=args.port, config=config,
                        require_token=True if args.require_token else None, allowed_hosts=tuple(args.allow_host),
                        reconstructor_b=reconstructor_b)
    except (OSError, RuntimeError) as err:
        print(f"refu-view: {err}", file=sys.stderr)
        return 2
    previous = signal.signal(signal.SIGTERM, _interrupt)  # so the finally below runs: uploads are removed
    stacks = hasattr(signal, "SIGUSR1") and sys.__stderr__ is not None
    if stacks:  # the process's own stderr (fd 2), also where sys.stderr is replaced (pytest's capture)
        faulthandler.register(signal.SIGUSR1, file=sys.__stderr__, all_threads=True)
    try:
        _announce(app, args, samples, Path(ckpt).name, reconstructor.checkpoint.available)
        while True:  # short sleeps: a signal the kernel hands to another thread is still acted on within 1 s
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, previous)
        if stacks:
            faulthandler.unregister(signal.SIGUSR1)
        closed = threading.Event()
        if stop_grace is not None:
            _exit_watchdog(stop_grace, closed, app.upload_dir)
        app.close()
        closed.set()
    return 0


def _exit_watchdog(seconds: float, closed: threading.Event, upload_dir: str) -> None:
    """Start a daemon thread that, if the process still runs ``seconds`` from now (stopping hung in
    ``app.close`` or at interpreter exit), prints every thread's stack, removes the uploads folder and ends the
    process: status 0 when ``closed`` was set (the viewer had stopped), else 1. A process that ends in time
    takes the daemon thread with it."""
    def expire() -> None:
        time.sleep(seconds)
        print(f"refu-view: stopping took over {seconds:.0f} s; ending the process. Where each thread was:",
              file=sys.__stderr__, flush=True)
        faulthandler.dump_traceback(file=sys.__stderr__, all_threads=True)
        shutil.rmtree(upload_dir, ignore_errors=True)
        os._exit(0 if closed.is_set() else 1)

    threading.Thread(target=expire, name="exit-watchdog", daemon=True).start()


def _announce(app, args: argparse.Namespace, samples: list, ckpt_name: str, stages) -> None:
    """Print where the viewer serves, and start on the first sample."""
    from refu_viewer.access import WILDCARD_HOSTS

    if app.port != args.port:
        print(f"refu-view: port {args.port} is taken; serving on {app.port}")
    print(f"refu-view: {ckpt_name} ({', '.join(stages)}) at {app.url}", flush=True)
    if args.host in WILDCARD_HOSTS:
        print(f"refu-view: on this machine: {app.url_for('127.0.0.1')}", flush=True)
    if samples and not args.no_start:
        app.submit(samples[0])
    elif not samples:
        print("refu-view: no sample to start with; upload an image in the browser (Input > Upload image)")


def exposure_warning(host: str) -> str | None:
    """The warning for a ``--host`` other machines can reach (any but a loopback address), else None."""
    from refu_viewer.access import is_loopback

    if is_loopback(host):
        return None
    return (f"refu-view: WARNING: --host {host or '(every interface)'} serves the viewer beyond this machine; "
            f"anyone who can reach it and has the URL with its token can upload images and download meshes")


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


if __name__ == "__main__":
    run()
