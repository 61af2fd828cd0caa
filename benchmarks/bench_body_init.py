"""The body stage, old path and new side by side on held-out synthetic renders: the estimator's two facing sectors
with 50 steps of body reference optimisation (``LEGACY_BODY_STAGE``) against MediaPipe's 3D landmarks as the start
(``refu.inputs.landmark_init``; a person whose face is not towards the camera from the estimator's sectors that
agree with MediaPipe's facing) with a shorter fit (``BodyStageSettings()``): per-vertex body error (cm), facing
error (degrees) and the stage's seconds.

    python benchmarks/bench_body_init.py --ckpt assets/demo.safetensors --data data/heldout_s1
                                         [--yaws 0,30,330,90,270,180] [--steps-old 50] [--steps-new 20]
                                         [--after-landmarks 0] [--away estimator] [--threads 1] [--subjects N]
                                         [--no-old] [--set lr=0.02] [--weight bones=0.0] [--cache DIR] [--save F]
                                         [--baseline]

Held-out data: ``refu-synth --out data/heldout_s1 --subjects 6 --seed 1 --test-fraction 1`` (seed 1: subjects the
demo checkpoint never trained on). Every subject is rendered from every ``--yaws`` source yaw (the dataset's own
renderer and framing, as in training), framed as a tensor input (``frame_inputs``), MediaPipe runs on the framed
view (``keypoints_for``; its time is counted in both paths, as the body stage counts it), then each path runs
``refu.pipeline.body.estimated_body``. Errors: mean distance between corresponding vertices of the fitted and the
true body in the source-canonical frame (cm, the subject's ``cm_per_unit``); facing: the difference of the yaws of
the global rotations (the way the body faces). ``front`` rows are views whose true facing is within 90 degrees of
the camera. Needs the photo extra (MediaPipe); without it the new path is the estimator's, as in the pipeline.

Under every new-path row, and for the means, the error is peeled apart (:func:`error_breakdown`): the centroid
offset along the camera axis (depth) and across it, what is left without it, the height ratio and what is left
without the best scale, the global rotation's error and what the best similarity leaves (PA, articulated pose and
shape), and that split into pose alone (true shape) and shape alone (true pose). ``--set`` and ``--weight`` change
the new path's ``BodyStageSettings`` and ``BodyFitWeights``; ``--cache`` keeps each view's framed input, keypoints
and truth so that such runs fit the very same inputs without rendering again.

Last measured (36 views, 6 held-out subjects x 6 yaws, 1 thread, shared machine): 13.79 cm as fitted; translation
2.36 of it (centroid 5.96 cm off in depth, 2.14 across), scale 0.25 (height 98.6%), global rotation 1.96 (14.0
degrees), leaving 9.22 cm after Procrustes: articulated pose 9.14 (true shape), shape 1.40 (true pose). The start
from MediaPipe's 3D landmarks is 15.55 cm (PA 9.72); the same start from the true keypoints, 2.02 cm PA: the error
is MediaPipe's 3D limb directions (depth), which no term of the fit (2D keypoints, silhouette, field conditioned on
the start) corrects (``oracle_pa``). The settings tried and their numbers: ``docs/body_fit_breakdown.md``.

With the defaults of the eighth session (a person whose face is not seen starts from the landmarks, not the
estimator; limbs turned to the 2D keypoints), same 36 views: 14.92 cm (PA 9.93), facing within 30 degrees 97%
(the old defaults 13.39 cm, 94%, in the same run); the real-photo benchmark that chose them is
``bench_real_multiview.py``.

Under each summary the landmark start is also rebuilt with each limb's depth sign, then its elevation, taken from
the truth (:func:`depth_oracles`): on those 36 views (thirteenth session) 10.06 cm PA as MediaPipe gives it, 8.51
with the signs right (28 of 288 limbs had it wrong), 4.99 with the elevations right.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch


def facing_deg(params) -> float:
    """Yaw (degrees) of the body's forward axis under its global rotation."""
    from scipy.spatial.transform import Rotation

    R = Rotation.from_rotvec(params.global_rotation).as_matrix()
    return float(np.degrees(np.arctan2(R[0, 2], R[2, 2])))


def angle_between(a: float, b: float) -> float:
    """|a - b| in degrees, wrapped into [0, 180]."""
    return abs((a - b + 180.0) % 360.0 - 180.0)


def similarity(P: np.ndarray, T: np.ndarray) -> tuple[float, np.ndarray, float]:
    """Umeyama: the scale ``s``, rotation ``R (3, 3)`` minimising ``|s R (P - mean P) - (T - mean T)|^2`` for
    corresponding points ``(N, 3)``, and the mean distance left (same units as the points)."""
    Pc, Tc = P - P.mean(0), T - T.mean(0)
    U, S, Vt = np.linalg.svd(Tc.T @ Pc)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / (Pc * Pc).sum())
    return s, R, float(np.linalg.norm(s * Pc @ R.T - Tc, axis=1).mean())


BREAKDOWN = ("v2v", "depth", "plane", "no_t", "height_pct", "no_ts", "rot_deg", "pa", "pa_pose", "pa_shape", "phen",
             "oracle_pa", "start_pa", "sign_pa", "elevation_pa", "sign_flips", "limbs")
"""Columns of :func:`error_breakdown`, in print order."""


def oracle_start_pa(body, truth, camera, cm: float) -> float:
    """Diagnosis, not inference: the PA error (cm) of the landmark start (``landmark_body``, the true shape) built
    from the true body's own keypoints as if MediaPipe had found them exactly (2D projected by ``camera``, 3D in the
    yaw-0 camera's axes, every weight 1). What the start's method leaves when the landmarks are right."""
    from refu.inputs.body_fit import KeypointTargets
    from refu.inputs.landmark_init import landmark_body
    from refu.inputs.photo import CORRESPONDENCES

    mesh = body.pose(truth)
    names = tuple(theirs for _, theirs, _ in CORRESPONDENCES)
    K = mesh.keypoints[[mesh.keypoint_names.index(n) for n in names]]
    uv = np.asarray(camera.project(K)[0])
    # Source-canonical world = our axes of the yaw-0 camera, which is what KeypointTargets.world means.
    targets = KeypointTargets(names=names, uv=uv, weight=np.ones(len(names)), world=K - K.mean(0), source="truth")
    found = landmark_body(body, targets, camera, shape=truth.shape)
    return float("nan") if found is None else similarity(body.pose(found[0]).vertices, mesh.vertices)[2] * cm


def limbs_with_true_depth(targets, truth_world: np.ndarray, mode: str, *, min_elevation: float = 0.2):
    """Diagnosis, not inference: ``targets`` (MediaPipe's) with each :data:`~refu.inputs.landmark_init.LIMBS`
    vector of its 3D ``world`` changed from the torso outwards (a child limb starts at its moved parent, the
    feet follow the ankles), keeping MediaPipe's length and image-plane direction. ``mode``: ``"sign"`` negates the
    limb's depth (its ``z``, the camera axis) where it points the other way than the truth's and the truth's
    elevation (``|z| / length``) is over ``min_elevation`` (a limb across the image plane has no sign to get
    wrong); ``"elevation"`` takes the truth's elevation itself. ``truth_world``: the true keypoints ``(K, 3)`` in
    the rows of ``targets.names``, in the same axes. Returns (targets, limbs whose sign was wrong, limbs seen)."""
    from refu.inputs.landmark_init import FOLLOWERS, LIMBS

    if mode not in ("sign", "elevation"):
        raise ValueError(f"mode must be 'sign' or 'elevation', got {mode!r}")
    index = {n: i for i, n in enumerate(targets.names)}
    original = np.array(targets.world, dtype=np.float64)
    world, wrong, seen = original.copy(), 0, 0
    for _, _, head, tail in LIMBS:
        if head not in index or tail not in index:
            continue
        h, t = index[head], index[tail]
        limb, true = original[t] - original[h], truth_world[t] - truth_world[h]
        length, true_length = float(np.linalg.norm(limb)), float(np.linalg.norm(true))
        seen += 1
        flipped = np.sign(limb[2]) != np.sign(true[2]) and abs(true[2]) > min_elevation * true_length
        wrong += int(flipped)
        if mode == "sign" and flipped:
            limb = limb * np.array([1.0, 1.0, -1.0])
        elif mode == "elevation":
            e = true[2] / true_length
            plane = limb[:2] / max(float(np.linalg.norm(limb[:2])), 1e-12)
            limb = length * np.concatenate([np.sqrt(max(1.0 - e * e, 0.0)) * plane, [e]])
        shift = world[h] + limb - world[t]
        world[t] += shift
        for follower in FOLLOWERS.get(tail, ()):
            if follower in index:
                world[index[follower]] += shift
    return replace(targets, world=world), wrong, seen


def depth_oracles(body, truth, camera, cm: float, keypoints) -> dict[str, float]:
    """Diagnosis, not inference: the PA error (cm) of the pipeline's landmark start (true shape, limbs turned to
    the 2D keypoints) from MediaPipe's ``keypoints`` as they are (``start_pa``), with each limb's depth sign
    taken from the truth (``sign_pa``) and with its elevation taken from the truth (``elevation_pa``), and how
    many limbs had the wrong sign (``sign_flips`` of ``limbs``): how much of the start's pose error a choice
    between a limb towards and away from the camera could remove, and how much needs its depth itself."""
    from refu.inputs.landmark_init import landmark_body

    nan = float("nan")
    if keypoints is None or keypoints.world is None:
        return {"start_pa": nan, "sign_pa": nan, "elevation_pa": nan, "sign_flips": nan, "limbs": nan}
    mesh = body.pose(truth)
    K = mesh.keypoints[[mesh.keypoint_names.index(n) for n in keypoints.names]]
    truth_world = K - K.mean(0)

    def start_pa(targets) -> float:
        found = landmark_body(body, targets, camera, shape=truth.shape, limbs_from_image=True)
        return nan if found is None else similarity(body.pose(found[0]).vertices, mesh.vertices)[2] * cm

    signed, wrong, seen = limbs_with_true_depth(keypoints, truth_world, "sign")
    return {"start_pa": start_pa(keypoints), "sign_pa": start_pa(signed),
            "elevation_pa": start_pa(limbs_with_true_depth(keypoints, truth_world, "elevation")[0]),
            "sign_flips": float(wrong), "limbs": float(seen)}


def error_breakdown(body, pred, truth, camera, cm: float, keypoints=None) -> dict[str, float]:
    """Where a fitted body's per-vertex error (cm) comes from, peeled off in this order (each a mean distance between
    corresponding vertices of the fitted and the true body, world box, times ``cm`` per unit):

    * ``v2v``: as fitted; ``depth`` and ``plane``: the offset of the vertex centroids along the camera's axis and
      across it (cm); ``no_t``: after moving the centroid onto the truth's (translation removed);
    * ``height_pct``: the fitted body's vertical extent against the truth's (%, 100 = same); ``no_ts``: after the
      least-squares scale about the centroid too (scale removed, no rotation);
    * ``rot_deg``: the angle between the fitted and the true global rotation; ``pa``: after the best similarity
      (Procrustes: translation, scale, rotation removed), i.e. what articulated pose and shape leave;
    * ``pa_pose``: the same for the true shape posed with the fitted pose and global rotation (pose alone);
      ``pa_shape``: the fitted shape in the true pose (shape alone); ``phen``: the largest phenotype difference;
    * ``oracle_pa``: :func:`oracle_start_pa` (the start's method on exact landmarks);
    * ``start_pa``, ``sign_pa``, ``elevation_pa``, ``sign_flips``, ``limbs``: :func:`depth_oracles` of MediaPipe's
      ``keypoints`` (NaN without them)."""
    from scipy.spatial.transform import Rotation

    P, T = body.pose(pred).vertices, body.pose(truth).vertices
    d = P.mean(0) - T.mean(0)
    axis = np.asarray(camera.R_world_cam)[:, 2]
    along = float(d @ axis)
    Pt = P - d
    Pc, Tc = Pt - T.mean(0), T - T.mean(0)
    s = float((Pc * Tc).sum() / (Pc * Pc).sum())
    _, _, pa = similarity(P, T)
    metric = {"normalisation": None, "translation_m": (0.0, 0.0, 0.0)}
    T_m = body.pose(replace(truth, **metric)).vertices
    pose_only = body.pose(replace(truth, pose=pred.pose, global_rotation=pred.global_rotation, **metric)).vertices
    shape_only = body.pose(replace(truth, shape=pred.shape, **metric)).vertices
    rel = Rotation.from_rotvec(pred.global_rotation) * Rotation.from_rotvec(truth.global_rotation).inv()
    return {
        "v2v": float(np.linalg.norm(P - T, axis=1).mean()) * cm,
        "depth": abs(along) * cm, "plane": float(np.linalg.norm(d - along * axis)) * cm,
        "no_t": float(np.linalg.norm(Pt - T, axis=1).mean()) * cm,
        "height_pct": 100.0 * float(np.ptp(P[:, 1]) / np.ptp(T[:, 1])),
        "no_ts": float(np.linalg.norm(s * Pc - Tc, axis=1).mean()) * cm,
        "rot_deg": float(np.degrees(rel.magnitude())),
        "pa": pa * cm,
        "pa_pose": similarity(pose_only, T_m)[2] * 100.0,  # metres -> cm
        "pa_shape": similarity(shape_only, T_m)[2] * 100.0,
        "phen": max(abs(pred.shape.get(k, 0.5) - truth.shape.get(k, 0.5)) for k in truth.shape),
        "oracle_pa": oracle_start_pa(body, truth, camera, cm),
        **depth_oracles(body, truth, camera, cm, keypoints),
    }


def overrides(items: list[str], cls, base=None):
    """``base`` (default ``cls()``) with ``name=value`` items (values read as Python literals) replaced."""
    import ast

    out = base if base is not None else cls()
    for item in items:
        name, _, value = item.partition("=")
        if not hasattr(out, name):
            raise SystemExit(f"{cls.__name__} has no field {name!r}")
        out = replace(out, **{name: ast.literal_eval(value)})
    return out


def parse(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ckpt", type=Path, default=Path("assets/demo.safetensors"))
    p.add_argument("--data", type=Path, default=Path("data/heldout_s1"))
    p.add_argument("--split", default="test")
    p.add_argument("--subjects", type=int, default=None, help="only the first N subjects")
    p.add_argument("--yaws", default="0,30,330,90,270,180", help="source yaws (degrees), comma-separated")
    p.add_argument("--steps-old", type=int, default=50)
    p.add_argument("--steps-new", type=int, default=None, help="default: BodyStageSettings().landmark_steps")
    p.add_argument("--after-landmarks", type=int, default=None,
                   help="estimator sectors fitted after the landmark start too (new path)")
    p.add_argument("--no-old", action="store_true", help="measure the new path only")
    p.add_argument("--away", choices=("landmarks", "estimator"), default=None,
                   help="new path: what starts a person whose face is not towards the camera (BodyStageSettings.away)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="new path: a BodyStageSettings field (repeatable), e.g. --set lr=0.02")
    p.add_argument("--weight", action="append", default=[], metavar="NAME=VALUE",
                   help="new path: a BodyFitWeights field (repeatable), e.g. --weight silhouette=2.0")
    p.add_argument("--baseline", action="store_true",
                   help="also a 'base' path: BodyStageSettings() with the --weight changes but none of --set, "
                        "--away, --after-landmarks, --steps-new (before/after in one run, e.g. --set start='lifter')")
    p.add_argument("--estimator-path", action="store_true",
                   help="also the path without MediaPipe: the estimator's sectors with the new fit sampling "
                        "(--steps-old steps)")
    p.add_argument("--cache", type=Path, default=None,
                   help="keep each view's framed input, keypoints and truth here and reuse them (see run_view)")
    p.add_argument("--save", type=Path, default=None, help="write every view's numbers and fitted body (JSON)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    return p.parse_args(argv)


def new_settings(args: argparse.Namespace):
    """The new path's BodyStageSettings from the defaults and the command line."""
    from refu.inputs.body_fit import BodyFitWeights
    from refu.pipeline.body import BodyStageSettings

    settings = overrides(args.set, BodyStageSettings)
    for name, value in (("estimator_after_landmarks", args.after_landmarks), ("landmark_steps", args.steps_new),
                        ("away", args.away)):
        if value is not None:
            settings = replace(settings, **{name: value})
    if args.weight:
        settings = replace(settings, weights=overrides(args.weight, BodyFitWeights, settings.weights))
    return settings


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    torch.set_num_threads(args.threads)

    from refu.data.dataset import RefuDataset, sample_config
    from refu.inputs.photo import mediapipe_available
    from refu.pipeline import Reconstructor
    from refu.pipeline.body import LEGACY_BODY_STAGE

    rec = Reconstructor.from_checkpoint(args.ckpt)
    if rec.estimator is None:
        raise SystemExit(f"{args.ckpt} has no body stage")
    yaws = [float(y) for y in args.yaws.split(",") if y.strip()]
    settings = new_settings(args)
    paths = ([] if args.no_old else [("old", LEGACY_BODY_STAGE, args.steps_old)]) + [
        ("new", settings, settings.landmark_steps)]
    if args.baseline:
        before = new_settings(argparse.Namespace(set=[], weight=args.weight, after_landmarks=None, steps_new=None,
                                                 away=None))
        paths.insert(len(paths) - 1, ("base", before, before.landmark_steps))
    if args.estimator_path:
        paths.append(("est", replace(settings, start="estimator"), args.steps_old))
    base = sample_config(rec.preset)
    first = RefuDataset(args.data, split=args.split, config=base, seed=0, views_per_subject=1)
    n = len(first.subjects) if args.subjects is None else min(args.subjects, len(first.subjects))
    print(f"{n} subject(s) of {args.data} x yaws {yaws}; MediaPipe {'installed' if mediapipe_available() else 'ABSENT'}"
          f"; {args.threads} thread(s); old: {args.steps_old} steps x 2 estimator sectors, 2000 occupancy vertices; "
          f"new: {settings}")
    print(f"{'subject':>14} {'yaw':>4} {'facing':>6} {'det s':>5} " + " ".join(
        f"{name + ' cm':>7} {name + ' deg':>7} {name + ' s':>6}" for name, _, _ in paths) + "  new path's start")
    rows = []
    for yaw in yaws:
        dataset = RefuDataset(args.data, split=args.split, config=replace(base, source_yaws=(yaw,)), seed=0,
                              views_per_subject=1)
        for i in range(n):
            rows.append(run_view(rec, dataset, i, paths, args.cache))
    summarise(rows, paths)
    if args.save is not None:
        import json

        args.save.write_text(json.dumps({"settings": repr(settings), "rows": rows}, indent=1))
        print(f"wrote {args.save}")
    return 0


def run_view(rec, dataset, i: int, paths, cache: Path | None = None) -> dict:
    """One view through every path: its row (errors, facing, seconds, breakdown of the new path) and its line.
    ``cache``: a folder keeping each view's framed input, MediaPipe keypoints (and their seconds) and truth, so that
    runs comparing settings fit the same inputs without rendering and detecting again."""
    from refu.inputs.body_estimator import canonical_params
    from refu.pipeline.records import FramedInputs
    from refu.pipeline.body import estimated_body, keypoints_for
    from refu.pipeline.stages import frame_inputs
    from refu.training.body import subject_body

    body = rec.body_model()
    yaw = float(dataset.config.source_yaws[0])
    cached = None if cache is None else cache / f"{dataset.subjects[i].id}_{yaw:.0f}.pt"
    if cached is not None and cached.exists():
        view = torch.load(cached, weights_only=False)
        inputs = FramedInputs(image=view["image"], mask=view["mask"], camera=view["camera"], mask_source="given")
        truth, cm, keypoints, detect = view["truth"], view["cm"], view["keypoints"], view["detect"]
    else:
        sample = dataset.assemble(i)
        truth = canonical_params(subject_body(dataset, i), float(sample.source_yaw))
        cm = float(sample.cm_per_unit)
        inputs = frame_inputs(sample.image, sample.mask, camera=sample.source_camera, background=(1.0, 1.0, 1.0))
        t0 = time.perf_counter()
        keypoints, _ = keypoints_for(inputs, enabled=True)
        detect = time.perf_counter() - t0
        if cached is not None:
            cache.mkdir(parents=True, exist_ok=True)
            torch.save({"image": inputs.image, "mask": inputs.mask, "camera": inputs.camera, "truth": truth, "cm": cm,
                        "keypoints": keypoints, "detect": detect}, cached)
    true_facing = facing_deg(truth)
    row = {"subject": dataset.subjects[i].id, "yaw": yaw,
           "front": angle_between(true_facing, 0.0) < 90.0, "detect": detect}
    cells, how = [], ""
    for name, settings, steps in paths:
        t0 = time.perf_counter()
        posed = estimated_body(rec.estimator, body, rec.initial, inputs, steps=steps,
                               resolution=rec.preset.body_resolution, keypoints=keypoints, settings=settings)
        seconds = time.perf_counter() - t0 + detect
        parts = error_breakdown(body, posed.params, truth, inputs.camera, cm, keypoints)
        fe = angle_between(facing_deg(posed.params), true_facing)
        row[name] = (parts["v2v"], fe, seconds)
        cells.append(f"{parts['v2v']:7.2f} {fe:7.1f} {seconds:6.2f}")
        if name == "new":
            how = posed.notes[0].split(",")[0].replace("body: ", "")
            row["breakdown"], row["params"] = parts, posed.params.to_dict()
        elif name == "base":
            row["base_breakdown"] = parts
    print(f"{row['subject']:>14} {row['yaw']:4.0f} {true_facing:6.0f} {detect:5.2f} " + " ".join(cells) + f"  {how}")
    b = row["breakdown"]
    print("    new: " + " ".join(f"{k} {b[k]:.2f}" for k in BREAKDOWN), flush=True)
    return row


def summarise(rows: list[dict], paths) -> None:
    """Means over all, front and away views: each path's error, facing and time, and the new path's breakdown."""
    for label, keep in (("all", lambda r: True), ("front", lambda r: r["front"]), ("away", lambda r: not r["front"])):
        chosen = [r for r in rows if keep(r)]
        if not chosen:
            continue
        parts = []
        for name, _, _ in paths:
            err, fe, sec = (np.array(c) for c in zip(*(r[name] for r in chosen)))
            parts.append(f"{name}: {err.mean():.2f} cm (median {np.median(err):.2f}), facing {fe.mean():.1f} deg "
                         f"(max {fe.max():.0f}, within 30: {100 * (fe <= 30).mean():.0f}%), {sec.mean():.2f} s "
                         f"(max {sec.max():.2f})")
        print(f"{label:>5} ({len(chosen)} views): " + " | ".join(parts))
        if "base_breakdown" in chosen[0]:
            pa = np.array([[r["base_breakdown"]["pa"], r["breakdown"]["pa"]] for r in chosen])
            print(f"{'':>5} PA (cm): base {pa[:, 0].mean():.2f} -> new {pa[:, 1].mean():.2f} (median change "
                  f"{np.median(pa[:, 1] - pa[:, 0]):+.2f}; new better in {(pa[:, 1] < pa[:, 0]).sum()}, worse in "
                  f"{(pa[:, 1] > pa[:, 0]).sum()} views)")
        mean = {k: float(np.nanmean([r["breakdown"][k] for r in chosen])) for k in BREAKDOWN}
        flips = int(np.nansum([r["breakdown"]["sign_flips"] for r in chosen]))
        limbs = int(np.nansum([r["breakdown"]["limbs"] for r in chosen]))
        print(f"{'':>5} new path's error, peeled (cm): as fitted {mean['v2v']:.2f} | centroid offset: depth "
              f"{mean['depth']:.2f}, image plane {mean['plane']:.2f} | translation removed {mean['no_t']:.2f} | "
              f"height {mean['height_pct']:.1f}% of the truth's; scale removed {mean['no_ts']:.2f} | global rotation "
              f"{mean['rot_deg']:.1f} deg; rotation removed (PA) {mean['pa']:.2f} | pose alone (true shape) "
              f"{mean['pa_pose']:.2f}, shape alone (true pose) {mean['pa_shape']:.2f}, largest phenotype error "
              f"{mean['phen']:.2f} | the start's method on exact landmarks (PA) {mean['oracle_pa']:.2f}")
        print(f"{'':>5} the landmark start (true shape), PA (cm): as MediaPipe gives it {mean['start_pa']:.2f} | each "
              f"limb's depth sign from the truth {mean['sign_pa']:.2f} ({flips} of {limbs} limbs had it wrong) | each "
              f"limb's elevation from the truth {mean['elevation_pa']:.2f}")


if __name__ == "__main__":
    raise SystemExit(main())
