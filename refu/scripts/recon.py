"""``refu-recon``: reconstruct one image with a checkpoint and write every result a user looks at.

Outputs in ``--out``: ``<mesh>.glb`` and ``<mesh>.ply`` (vertex colours; PLY also carries the gammas)
for the initial, refined and fused meshes (``.obj`` with ``--obj``), ``input.png`` and ``mask.png`` (the
framed source view and its mask), ``coarse_back.png``, ``refined_back.png``, ``back_mask.png``,
``warp.png`` (colour-coded: red = source x, green = source y) and ``warp.npy`` (raw (2, H, W) source
coordinates, -2 off the mask), ``gamma_<mesh>_front.png`` / ``_back.png`` (meshes coloured by their
gammas: red = predicted colour, green = source image, blue = back view) and ``recon.json`` (settings,
timings, notes, what is missing), and the fitted body: ``body.json`` (``refu.body/1``, the format ``--body``
reads, so a later run can start from it) and ``body.ply`` (the posed body mesh, in the frame of the other
meshes; ``.obj`` too with ``--obj``). Existing outputs are never overwritten without ``--overwrite``.

The 4-view variant (supplementary C.2: a checkpoint whose fusion field takes the back, left and right views,
``refu-train fusion --views 4``) also writes ``coarse_left.png``, ``refined_left.png``, ``left_mask.png`` and the
same for ``right``. ``--views 4`` asks for it and is refused in one line with a 2-view checkpoint (``--views 2``
likewise with a 4-view one); without ``--views`` the checkpoint decides.

An image with no ``--mask`` and no transparency in which MediaPipe (the ``photo`` extra) finds no person is
refused in one line that says how to go on; a partial body (a half-body portrait) is reconstructed with a note.

All or nothing: ``--out`` is checked before any work, every file is written (and each write checked) into a
temporary sibling folder, which is renamed onto ``--out`` at the end (a previous ``--out`` is replaced only
then), so a full disk or a read-only folder gives one line and leaves nothing behind (``refu.outputs``).
Any ``--threshold`` in (0, 1) works: the grids' exact band is widened to include it.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from refu.outputs import (OutputError, checked_imwrite, checked_save_npy, commit_folder, describe_os_error,
                          discard_folder, stage_folder)

DEFAULT_CKPT = Path(__file__).resolve().parents[2] / "assets" / "demo.safetensors"
SIDE_NAMES = ("left", "right")
"""The 4-view variant's side views (``refu.refine.warp.TARGET_NAMES`` after the back)."""


EPILOG = """outputs in --out: initial / refined / fused .glb and .ply meshes (.obj with --obj); input.png and
mask.png (the framed source view); coarse_back.png, refined_back.png, back_mask.png (and coarse_left /
refined_left / left_mask and the same for right with a 4-view checkpoint); warp.png and warp.npy;
gamma_<mesh>_front.png / _back.png; body.json (the fitted body, refu.body/1: give it back with --body) and
body.ply (the posed body mesh, same frame as the meshes; .obj with --obj); recon.json (settings, timings,
notes, what is missing). An image without --mask or transparency in which MediaPipe finds no person is
refused; a partial body (e.g. a half-body portrait) is reconstructed with a note."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="refu-recon", description="Reconstruct a textured 3D person from one image "
                                "(initial, refined and fused meshes, back views, warp, gammas, fitted body).",
                                epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("image", type=Path, help="PNG, JPEG or WebP image of one person")
    p.add_argument("--mask", type=Path, default=None, help="foreground mask image (default: the image's alpha "
                   "channel, else automatic segmentation)")
    p.add_argument("--body", type=Path, default=None, help="body parameters: refu.body/1 JSON in the framed world "
                   "(Anny, SMPL or SMPL-X), or an SMPL/SMPL-X fit (.npz, .pkl or .json with betas, global_orient, "
                   "body_pose, ...), framed alone and facing the camera; SMPL needs the smpl extra and the licensed "
                   "model files (default: estimate with the checkpoint's body estimator)")
    p.add_argument("--smpl-dir", type=Path, default=None, help="folder of the licensed SMPL/SMPL-X model files "
                   "(SMPLX_NEUTRAL.npz, SMPL_NEUTRAL.pkl, ... or the official smplx/ and smpl/ sub-folders; default: "
                   "$REFU_SMPL_DIR, else ~/.cache/refu/smpl)")
    p.add_argument("--smpl-gender", choices=("auto", "neutral", "male", "female"), default="auto",
                   help="SMPL/SMPL-X model for an SMPL body (default auto: the file's gender, else neutral)")
    p.add_argument("--ckpt", type=Path, default=None, help=f"checkpoint (default: the bundled demo, {DEFAULT_CKPT})")
    p.add_argument("--out", type=Path, required=True, help="output folder: new, empty, or an earlier "
                   "refu-recon output (with --overwrite); written all at once, or not at all")
    p.add_argument("--resolution", type=int, default=256, help="occupancy grid resolution, 32-512 (default 256)")
    p.add_argument("--threshold", type=float, default=0.5, help="occupancy threshold of the meshes (default 0.5)")
    p.add_argument("--segmentation", choices=("auto", "mediapipe", "colour"), default="auto",
                   help="mask method when no mask or alpha is given: MediaPipe (the photo extra), the colour model, "
                   "or auto (MediaPipe checks there is a person, refusing the image otherwise, and makes the mask "
                   "unless the background is a clean backdrop; the colour model, unchecked, without the extra)")
    p.add_argument("--no-keypoints", action="store_true", help="do not use MediaPipe's keypoints in the body fit")
    p.add_argument("--body-start", choices=("landmarks", "lifter", "estimator"), default="landmarks",
                   help="where an estimated body starts: MediaPipe's 3D landmarks (default), the same with their "
                   "depth from the learned lifter (better on synthetic views, worse on a real photo so far), or "
                   "the checkpoint's estimator")
    p.add_argument("--obj", action="store_true", help="also write OBJ meshes")
    p.add_argument("--exact", action="store_true", help="the reference paths: the back view rendered along whole "
                   "rays and mesh colours queried at every vertex (slower; default: guided by the grids)")
    p.add_argument("--views", type=int, choices=(2, 4), default=None, help="views fused: 2 (source and refined "
                   "back, the paper's default) or 4 (source and refined back, left and right: the 4-view variant); "
                   "must be what the checkpoint's fusion field takes (default: the checkpoint's)")
    p.add_argument("--no-mirror-average", dest="mirror_average", action="store_false",
                   help="refine each target view once, as the paper (default: refined as seen and mirrored "
                   "left-right, the two averaged; twice the refiner's time, better held-out back views)")
    p.add_argument("--device", default="cpu", help="cpu, cuda, ... (default cpu)")
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs in --out")
    return p


def _fail(message: str) -> int:
    print(f"refu-recon: {message}", file=sys.stderr)
    return 2


def _write_png(path: Path, image) -> None:
    import cv2

    a = np.asarray(image, dtype=np.float32)
    if a.ndim == 3 and a.shape[0] in (1, 3) and a.shape[-1] not in (1, 3):
        a = a.transpose(1, 2, 0)
    a = (a.clip(0, 1) * 255).round().astype(np.uint8)
    if a.ndim == 3 and a.shape[-1] == 3:
        a = cv2.cvtColor(a, cv2.COLOR_RGB2BGR)
    checked_imwrite(path, a.squeeze())


def output_names(obj: bool) -> list[str]:
    """Every file ``refu-recon`` may write (to check for overwrites before any work)."""
    names = ["input.png", "mask.png", "coarse_back.png", "refined_back.png", "back_mask.png", "warp.png",
             "warp.npy", "recon.json", "body.json", "body.ply"] + (["body.obj"] if obj else [])
    names += [f"{kind}_{side}.png" for side in SIDE_NAMES for kind in ("coarse", "refined")]
    names += [f"{side}_mask.png" for side in SIDE_NAMES]
    for mesh in ("initial", "refined", "fused"):
        names += [f"{mesh}.glb", f"{mesh}.ply"] + ([f"{mesh}.obj"] if obj else [])
        names += [f"gamma_{mesh}_front.png", f"gamma_{mesh}_back.png"]
    return names


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    ckpt = args.ckpt or DEFAULT_CKPT
    if not ckpt.is_file():
        return _fail(f"no checkpoint at {ckpt}" + ("" if args.ckpt else " (the bundled demo is missing; pass --ckpt)"))
    if not 32 <= args.resolution <= 512:
        return _fail(f"--resolution must be between 32 and 512, got {args.resolution}")
    if not 0.0 < args.threshold < 1.0:
        return _fail(f"--threshold must lie in (0, 1), got {args.threshold}")
    for name, path in (("image", args.image), ("--mask", args.mask), ("--body", args.body)):
        if path is not None and not path.is_file():
            return _fail(f"{name} {path}: no such file")
    if args.smpl_dir is not None and not args.smpl_dir.is_dir():
        return _fail(f"--smpl-dir {args.smpl_dir}: no such folder")
    try:  # before any work: a bad --out is found now, not after the reconstruction
        staged = stage_folder(args.out, owned=output_names(True), overwrite=args.overwrite)
    except OutputError as err:
        return _fail(str(err))
    try:
        rec = _reconstruct(args, ckpt)
        if isinstance(rec, str):
            discard_folder(staged)
            return _fail(rec)
        write_outputs(rec, staged.tmp, obj=args.obj, settings=_settings(args, ckpt))
        commit_folder(staged)
    except OSError as err:
        discard_folder(staged)
        return _fail(f"{describe_os_error(err, staged.final(err.filename))} (nothing was written to {args.out})")
    except OutputError as err:
        return _fail(f"{err} (nothing was written to {args.out})")
    except BaseException:
        discard_folder(staged)
        raise
    for note in rec.notes:
        print(f"note: {note}")
    for item in rec.missing:
        print(f"missing: {item}")
    print(f"wrote {args.out} ({sum(rec.timings.values()):.1f} s)")
    return 0


def _settings(args: argparse.Namespace, ckpt: Path) -> dict:
    return {"image": str(args.image), "mask": None if args.mask is None else str(args.mask),
            "body": None if args.body is None else str(args.body), "checkpoint": str(ckpt),
            "resolution": args.resolution, "threshold": args.threshold, "device": args.device,
            "smpl_dir": None if args.smpl_dir is None else str(args.smpl_dir), "smpl_gender": args.smpl_gender,
            "exact": bool(args.exact), "views": args.views, "mirror_average": bool(args.mirror_average)}


def _reconstruct(args: argparse.Namespace, ckpt: Path):
    """The :class:`~refu.pipeline.Reconstruction`, or the one-line message of why there is none."""
    from tqdm import tqdm

    from refu.checkpoint import CheckpointError
    from refu.inputs.image import InputError
    from refu.pipeline import STAGES, ReconstructionError, Reconstructor, ReconstructOptions

    bar = tqdm(total=len(STAGES), desc="reconstruct", unit="stage", leave=False)
    done: set[str] = set()

    def progress(stage: str, fraction: float) -> None:
        bar.set_postfix_str(stage)
        if fraction >= 1.0 and stage not in done:
            done.add(stage)
            bar.update(1)

    try:
        reconstructor = Reconstructor.from_checkpoint(ckpt, device=args.device)
        options = ReconstructOptions(resolution=args.resolution, threshold=args.threshold,
                                     segmentation=args.segmentation,
                                     keypoints="off" if args.no_keypoints else "auto", body_start=args.body_start,
                                     smpl_dir=args.smpl_dir, smpl_gender=args.smpl_gender,
                                     back_view="exact" if args.exact else "guided",
                                     mesh_colours="query" if args.exact else "grid", views=args.views,
                                     mirror_average=args.mirror_average)
        reconstructor.target_views(options)  # a --views the checkpoint cannot serve: one line, before any work
        return reconstructor.reconstruct(args.image, args.mask, args.body, options=options, progress=progress)
    except (InputError, ReconstructionError, CheckpointError, ValueError) as err:
        return str(err)
    finally:
        bar.close()


def write_outputs(rec, out: Path, *, obj: bool, settings: dict) -> None:
    """Write a :class:`~refu.pipeline.Reconstruction`'s files (see the module docstring) into ``out``."""
    from refu.extraction.views import render_vertex_colours
    from refu.pipeline import gamma_rgb
    from refu.refine.warp import warp_to_image

    out.mkdir(parents=True, exist_ok=True)  # a fresh staging folder in refu-recon
    _write_png(out / "input.png", rec.inputs.image.numpy())
    _write_png(out / "mask.png", rec.inputs.mask.numpy())
    if rec.back_view is not None:
        _write_png(out / "coarse_back.png", rec.back_view.coarse_back[0].cpu().numpy())
        _write_png(out / "back_mask.png", rec.back_view.mask[0].cpu().numpy())
        _write_png(out / "warp.png", warp_to_image(rec.back_view.warp)[0].cpu().numpy())
        checked_save_npy(out / "warp.npy", rec.back_view.warp[0].cpu().numpy().astype(np.float32))
    if rec.refined is not None:
        _write_png(out / "refined_back.png", rec.refined.image.cpu().numpy())
    for side in rec.side_views:  # the 4-view variant's left and right views
        _write_png(out / f"coarse_{side.name}.png", side.coarse.coarse_back[0].cpu().numpy())
        _write_png(out / f"{side.name}_mask.png", side.coarse.mask[0].cpu().numpy())
        if side.refined is not None:
            _write_png(out / f"refined_{side.name}.png", side.refined.image.cpu().numpy())
    meshes = {}
    for name, mesh in rec.meshes.items():
        if mesh.is_empty:
            continue
        for ext in ("glb", "ply") + (("obj",) if obj else ()):
            mesh.export(out / f"{name}.{ext}")
        gamma = mesh.attributes.get("gamma")
        if gamma is not None:
            colours = gamma_rgb(name, gamma)
            for view, cam in (("front", rec.inputs.camera), ("back", rec.inputs.camera.with_yaw(180.0))):
                _write_png(out / f"gamma_{name}_{view}.png",
                           render_vertex_colours(mesh.vertices, mesh.faces, colours, cam))
        meshes[name] = {"vertices": int(len(mesh.vertices)), "faces": int(len(mesh.faces))}
    _write_body(rec, out, obj=obj)
    body, estimated = rec.posed.params, rec.posed.estimated
    doc = {"format": "refu.recon/1", "settings": settings, "timings_s": {k: round(v, 3) for k, v in rec.timings.items()},
           "meshes": meshes, "notes": list(rec.notes), "missing": list(rec.missing),
           "mask_source": rec.inputs.mask_source, "keypoints_used": rec.posed.keypoints is not None,
           "body": None if body is None else body.to_dict(), "body_estimated": None if estimated is None else
           estimated.to_dict(), "missing_body_parts": _missing_body_parts(rec)}
    (out / "recon.json").write_text(json.dumps(doc, indent=1))


def _write_body(rec, out: Path, *, obj: bool) -> None:
    """``body.json`` (the body the meshes were conditioned on, ``refu.body/1``; none when a posed mesh was given
    instead of parameters) and ``body.ply`` (that body posed, world box, like the meshes)."""
    import trimesh

    if rec.posed.params is not None:
        rec.posed.params.save(out / "body.json")
    body = trimesh.Trimesh(rec.posed.mesh.vertices, rec.posed.mesh.faces, process=False)
    for ext in ("ply",) + (("obj",) if obj else ()):
        body.export(file_obj=str(out / f"body.{ext}"), file_type=ext)


def _missing_body_parts(rec) -> list[str] | None:
    """The body parts MediaPipe saw none of (``refu.inputs.photo.missing_parts``), None when it did not look."""
    if rec.inputs.person is None:
        return None
    from refu.inputs.photo import missing_parts

    return list(missing_parts(rec.inputs.person))


if __name__ == "__main__":
    sys.exit(main())
