"""A body that starts from what the photo shows: MediaPipe's 3D world landmarks -> an Anny pose and placement.

MediaPipe Pose gives, beside its 2D landmarks, 3D "world" landmarks in metres, centred between the hips, in the
camera's axes (x image-right, y image-down, z away from the camera; :class:`refu.inputs.photo.PhotoPerson`).
:class:`~refu.inputs.body_fit.KeypointTargets` carries them in our axes for the yaw-0, pitch-0 camera (``x, -y, -z``);
:func:`landmark_directions` turns them into the world of any source camera (its ``R_world_cam``). From them:

* the **facing** (the global rotation): the torso frame of the shoulders and hips, left = the mean of the
  right-to-left vectors across the shoulders and across the hips, up = hips' midpoint to the shoulders'
  midpoint, forward = left x up (:func:`refu.body.rotations.frame_from_axes`), compared with the same frame of
  the body model's own keypoints at rest. Its sign comes from which side MediaPipe calls left (on held-out
  renders at any yaw, backs included, MediaPipe's torso yaw was within 3-27 degrees, mean 10). Should it swap
  the sides of a person whose face is turned towards the camera (:func:`face_towards_camera`: the nose seen and
  in front of the ears, which needs no left or right), the sides are swapped back (:func:`swap_sides`, 2D
  keypoints included); a body with such a face never faces more than 90 degrees away (:func:`facing_camera`);
* **limb rotations** (upper arm, forearm, thigh, shin): Anny's ``local-ref`` pose composes a bone's world
  rotation as its parent's times its own delta, the delta in Anny's world-aligned axes
  (``anny.utils.kinematics``), so each limb's delta is the shortest arc from its rest direction (the body
  model's keypoints at rest: shoulder -> elbow, elbow -> wrist, hip -> knee, knee -> ankle) to the landmark
  direction brought back into the parent's frame (the global rotation's and, for a forearm or shin, the upper
  arm's or thigh's). No twist is recovered; the fit sees the 2D keypoints and may add one;
* the **placement**: the normalisation's scale and image-plane translation that put the body model's projected
  keypoints on the 2D landmarks (least squares; depth: the body's box centre at z = 0, as the data place it).

Everything is a pure function of the targets, the body model and the camera; :func:`landmark_body` assembles a
:class:`~refu.body.model.BodyParams` in the source-canonical world box, the start of body reference optimisation.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np
import torch

from refu.body.anny_backend import AnnyBody
from refu.body.frames import TARGET_HEIGHT, Normalisation, R_world_anny
from refu.body.model import BodyParams
from refu.body.rotations import frame_from_axes, matrix_to_rotvec, shortest_arc, yaw_of
from refu.cameras import Camera
from refu.inputs.body_fit import KeypointTargets

if TYPE_CHECKING:
    from refu.body.pose_lifter import PoseLifter

TORSO = ("left_shoulder", "right_shoulder", "left_hip", "right_hip")
"""Keypoints of the torso frame (all four are needed)."""
LIMBS: tuple[tuple[str, str | None, str, str], ...] = (
    ("upperarm01.L", None, "left_shoulder", "left_elbow"), ("lowerarm01.L", "upperarm01.L", "left_elbow", "left_wrist"),
    ("upperarm01.R", None, "right_shoulder", "right_elbow"),
    ("lowerarm01.R", "upperarm01.R", "right_elbow", "right_wrist"),
    ("upperleg01.L", None, "left_hip", "left_knee"), ("lowerleg01.L", "upperleg01.L", "left_knee", "left_ankle"),
    ("upperleg01.R", None, "right_hip", "right_knee"), ("lowerleg01.R", "upperleg01.R", "right_knee", "right_ankle"))
"""(Anny bone, its posed ancestor among these or None (torso at rest), keypoint at the bone's head, keypoint at its
end), parents before children. Every Anny bone between them stays at rest, so the parent's world rotation is the
global rotation times the listed ancestor's delta."""


@dataclass(frozen=True)
class LandmarkPose:
    """What the landmarks say about the body (source-canonical world, our axes)."""

    global_rotation: np.ndarray
    """(3, 3) rotation of the body about its root (our axes)."""
    pose: dict[str, tuple[float, float, float]]
    """Anny local-ref axis-angles (radians) of the :data:`LIMBS` whose two landmarks were used."""
    facing_deg: float
    """Yaw of the body's forward axis (degrees, 0 = towards the camera at yaw 0, +-180 = away)."""
    face_visible: bool
    """Whether a face turned towards the camera was seen (:func:`face_towards_camera`)."""
    swapped: bool
    """Whether MediaPipe's left and right were swapped to make a visible face face the camera."""
    targets: KeypointTargets
    """The targets the pose came from (sides swapped when ``swapped``): the fit's keypoints."""


def face_towards_camera(targets: KeypointTargets, camera: Camera, *, min_visibility: float = 0.5) -> bool:
    """Whether ``targets`` show a face turned towards ``camera``: the nose seen with visibility >=
    ``min_visibility`` (the weight divided by its correspondence weight in
    :data:`refu.inputs.photo.CORRESPONDENCES`) and, in the 3D landmarks, in front of the ears' midpoint as seen from
    the camera. Left and right do not enter (the midpoint is the same either way), so a detector that swapped a
    person's sides still says which way the face turns. MediaPipe's visibility alone does not: on renders seen
    from behind it gave the nose and eyes 0.98-1.0."""
    from refu.inputs.photo import CORRESPONDENCES

    per = {theirs: w for _, theirs, w in CORRESPONDENCES}
    vis = {n: targets.weight[i] / per.get(n, 1.0) for i, n in enumerate(targets.names)}
    seen = landmark_directions(targets, camera)
    if vis.get("nose", 0.0) < min_visibility or any(n not in seen for n in ("nose", "left_ear", "right_ear")):
        return False
    head = seen["nose"] - 0.5 * (seen["left_ear"] + seen["right_ear"])
    return bool(head @ (-np.asarray(camera.R_world_cam)[:, 2]) > 0)


def swap_sides(targets: KeypointTargets) -> KeypointTargets:
    """``targets`` with every ``left_*`` keypoint renamed ``right_*`` and back (a person whose sides the
    detector swapped); rows keep their order, so the data stay where they were seen."""

    def other(name: str) -> str:
        for a, b in (("left_", "right_"), ("right_", "left_")):
            if name.startswith(a):
                return b + name[len(a):]
        return name

    return replace(targets, names=tuple(other(n) for n in targets.names))


def landmark_directions(targets: KeypointTargets, camera: Camera, *, unseen: bool = False) -> dict[str, np.ndarray]:
    """The seen 3D landmarks (positive weight; with ``unseen`` every row) by name, ``(3,)`` each, in the world of
    ``camera`` (our axes; the targets' ``world`` is in the axes of a yaw-0, pitch-0 camera). Empty when the
    targets carry no 3D."""
    if targets.world is None:
        return {}
    # targets.world = diag(1, -1, -1) @ camera-axes point; R_world_cam maps camera axes into the world.
    to_world = np.asarray(camera.R_world_cam) @ np.diag([1.0, -1.0, -1.0])
    world = targets.world @ to_world.T
    return {n: world[i] for i, n in enumerate(targets.names) if unseen or targets.weight[i] > 0}


def torso_rotation(points: dict[str, np.ndarray]) -> np.ndarray | None:
    """``(3, 3)`` torso frame (columns left, up, forward; :func:`frame_from_axes`) of :data:`TORSO` keypoints in
    ``points`` (name -> (3,)), or None when one of them is missing."""
    if any(n not in points for n in TORSO):
        return None
    p = {n: torch.as_tensor(points[n], dtype=torch.float64) for n in TORSO}
    left = (p["left_shoulder"] - p["right_shoulder"]) + (p["left_hip"] - p["right_hip"])
    up = 0.5 * (p["left_shoulder"] + p["right_shoulder"]) - 0.5 * (p["left_hip"] + p["right_hip"])
    return frame_from_axes(left, up).numpy()


def rest_keypoints(body: AnnyBody, shape: dict[str, float]) -> dict[str, np.ndarray]:
    """The body model's keypoints (name -> (3,), metres, our axes, no global rotation) at rest for ``shape``."""
    mesh = body.pose(BodyParams(backend=body.name, shape=dict(shape)))
    return {n: mesh.keypoints[i] for i, n in enumerate(mesh.keypoint_names)}


def landmark_pose(targets: KeypointTargets, rest: dict[str, np.ndarray], camera: Camera, *,
                  min_face_visibility: float = 0.5, swap_margin_deg: float = 20.0, unseen: bool = True
                  ) -> LandmarkPose | None:
    """The global rotation and limb rotations that turn a body with keypoints ``rest`` (:func:`rest_keypoints`)
    into the pose of ``targets``' 3D landmarks seen by ``camera`` (see the module docstring); None when the
    targets carry no 3D landmarks or miss a torso keypoint. ``unseen``: use the 3D landmarks MediaPipe saw with
    low visibility too (it still places an occluded limb, usually plausibly, and the rest pose is no better: on 12
    held-out views the start's error fell from 17.2 to 13.9 cm with them). With a face towards the camera, sides
    are swapped when the torso faces more than ``90 + swap_margin_deg`` degrees away from the camera (a side view
    with a visible profile is not a mirror image), and a facing still beyond 90 degrees is turned back to 90
    (:func:`facing_camera`)."""
    face = face_towards_camera(targets, camera, min_visibility=min_face_visibility)
    seen = landmark_directions(targets, camera, unseen=unseen)
    F_seen = torso_rotation(seen)
    F_rest = torso_rotation(rest)
    if F_seen is None or F_rest is None:
        return None
    swapped = False
    toward = -np.asarray(camera.R_world_cam)[:, 2]  # from the subject towards the camera
    if face and F_seen[:, 2] @ toward < -np.sin(np.deg2rad(swap_margin_deg)):
        # A visible face, yet the torso's forward points well away from the camera: MediaPipe swapped the sides.
        targets, swapped = swap_sides(targets), True
        seen = landmark_directions(targets, camera, unseen=unseen)
        F_seen = torso_rotation(seen)
    G = F_seen @ F_rest.T
    if face:
        G = facing_camera(G, camera)
    a = np.asarray(R_world_anny)
    to_anny = torch.as_tensor(a.T @ G.T)  # our posed directions -> Anny's axes before the global rotation
    deltas: dict[str, torch.Tensor] = {}
    for bone, parent, head, tail in LIMBS:
        if head not in seen or tail not in seen:
            continue
        rest_dir = torch.as_tensor(a.T @ (rest[tail] - rest[head]))
        target = to_anny @ torch.as_tensor(seen[tail] - seen[head])
        if parent is not None and parent in deltas:
            target = deltas[parent].T @ target
        deltas[bone] = shortest_arc(rest_dir, target)
    pose = {bone: tuple(float(x) for x in matrix_to_rotvec(D)) for bone, D in deltas.items()}
    facing = float(yaw_of(torch.as_tensor(G)))
    return LandmarkPose(global_rotation=G, pose=pose, facing_deg=facing, face_visible=face, swapped=swapped,
                        targets=targets)


def facing_camera(R: np.ndarray, camera: Camera, *, limit_deg: float = 90.0) -> np.ndarray:
    """``(3, 3)`` body rotation ``R`` (our axes) turned about the world's +Y, as little as possible, so that its
    forward axis (``R[:, 2]``) is at most ``limit_deg`` degrees (in yaw) from the direction towards ``camera``."""
    toward = -np.asarray(camera.R_world_cam)[:, 2]
    yaw_cam = np.degrees(np.arctan2(toward[0], toward[2]))
    yaw_body = np.degrees(np.arctan2(R[0, 2], R[2, 2]))
    off = (yaw_body - yaw_cam + 180.0) % 360.0 - 180.0
    if abs(off) <= limit_deg:
        return R
    turn = np.deg2rad(np.sign(off) * limit_deg - off)
    c, s = np.cos(turn), np.sin(turn)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]) @ R


FOLLOWERS: dict[str, tuple[str, ...]] = {"left_ankle": ("left_heel", "left_big_toe"),
                                         "right_ankle": ("right_heel", "right_big_toe")}
"""Keypoints carried along, unchanged relative to it, when :func:`limbs_in_image` moves a limb's end keypoint."""


def limbs_in_image(targets: KeypointTargets, *, min_plane: float = 1e-3, max_elevation: float = 0.97
                   ) -> KeypointTargets:
    """``targets`` with each :data:`LIMBS` direction of its 3D ``world`` turned to point where the 2D keypoints
    point in the image, keeping its elevation out of the image plane and its length.

    The 2D landmarks are accurate; the 3D ones are not (in depth, but in the image plane too: on the 36 held-out
    views of ``benchmarks/bench_body_init.py`` MediaPipe's limb directions were 15.9 degrees off on average, 14.7
    with their image-plane part taken from the 2D landmarks; the lifter's 12.0 -> 10.8). ``world`` is in our axes of
    a yaw-0, pitch-0 camera (:class:`~refu.inputs.body_fit.KeypointTargets`), so a limb's image-plane direction is
    ``(du, -dv)`` of its 2D keypoints and its elevation its ``z`` over its length. Limbs are rebuilt from the torso
    outwards (a forearm starts at the moved elbow); the torso's keypoints (the facing), the head's and any limb whose
    2D length is under ``min_plane`` image units or whose elevation's sine is over ``max_elevation`` (pointing at or
    away from the camera, where the image says little about its direction) keep their 3D."""
    if targets.world is None:
        return targets
    index = {n: i for i, n in enumerate(targets.names)}
    world = np.array(targets.world, dtype=np.float64)
    original = np.array(targets.world, dtype=np.float64)
    for _, _, head, tail in LIMBS:
        if head not in index or tail not in index:
            continue
        h, t = index[head], index[tail]
        limb = original[t] - original[h]
        length = float(np.linalg.norm(limb))
        du = targets.uv[t] - targets.uv[h]
        plane = np.array([du[0], -du[1]])
        norm = float(np.linalg.norm(plane))
        if length < 1e-9 or norm < min_plane or abs(limb[2]) / length > max_elevation:
            moved = limb
        else:
            e = limb[2] / length
            moved = length * np.concatenate([np.sqrt(max(1.0 - e * e, 0.0)) * plane / norm, [e]])
        shift = world[h] + moved - world[t]
        world[t] += shift
        for follower in FOLLOWERS.get(tail, ()):
            if follower in index:
                world[index[follower]] += shift
    return replace(targets, world=world, source=f"{targets.source}, limbs turned to the 2D keypoints")


def landmark_body(body: AnnyBody, targets: KeypointTargets, camera: Camera, *, shape: dict[str, float] | None = None,
                  pose: dict[str, tuple[float, float, float]] | None = None, min_face_visibility: float = 0.5,
                  unseen: bool = True, lifter: PoseLifter | None = None, limbs_from_image: bool = False
                  ) -> tuple[BodyParams, LandmarkPose] | None:
    """A body posed from ``targets`` (:func:`landmark_pose`) with ``shape`` (default: the average phenotypes) and
    ``pose`` for the bones the landmarks do not set (default: rest), placed in the world box of ``camera`` so
    that its keypoints project onto the targets' 2D keypoints (:func:`placement`); None when the landmarks do
    not give a torso. ``lifter``: the targets' 3D landmarks are first replaced by its lifted ones
    (:meth:`refu.body.pose_lifter.PoseLifter.lift`), which the returned ``LandmarkPose.targets`` then carry;
    ``limbs_from_image``: then the limbs' image-plane directions are taken from the 2D keypoints
    (:func:`limbs_in_image`)."""
    if lifter is not None and targets.world is not None:
        targets = lifter.lift(targets)
    if limbs_from_image:
        targets = limbs_in_image(targets)
    shape = dict(body.default_shape(), **(shape or {}))
    found = landmark_pose(targets, rest_keypoints(body, shape), camera, min_face_visibility=min_face_visibility,
                          unseen=unseen)
    if found is None:
        return None
    params = BodyParams(backend=body.name, shape=shape, pose={**(pose or {}), **found.pose},
                        global_rotation=tuple(float(x) for x in
                                              matrix_to_rotvec(torch.as_tensor(found.global_rotation))))
    return params.with_normalisation(placement(body, params, found.targets, camera)), found


def placement(body: AnnyBody, params: BodyParams, targets: KeypointTargets, camera: Camera, *,
              iterations: int = 50) -> Normalisation:
    """The normalisation (scale, translation) of the metric body ``params`` into ``camera``'s world box that puts
    its keypoints' projections on ``targets.uv`` (weighted least squares over scale and the image-plane
    translation, Gauss-Newton through the camera's projection; depth: the body's box centre at z = 0)."""
    mesh = body.pose(params)  # metres (no normalisation yet)
    index = [mesh.keypoint_names.index(n) for n in targets.names]
    K = torch.as_tensor(mesh.keypoints[index], dtype=torch.float64)
    lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
    centre = torch.as_tensor(0.5 * (lo + hi), dtype=torch.float64)
    w = torch.as_tensor(targets.weight, dtype=torch.float64)
    uv = torch.as_tensor(targets.uv, dtype=torch.float64)
    # Start: the data's rule (TARGET_HEIGHT units tall), centred; the keypoints then decide.
    scale0 = TARGET_HEIGHT / max(float(hi[1] - lo[1]), 1e-3)
    x = torch.tensor([np.log(scale0), 0.0, 0.0], dtype=torch.float64)

    def residual(x: torch.Tensor) -> torch.Tensor:
        # x = (log scale, world x and y of the body's box centre); the centre's depth stays 0.
        p = torch.exp(x[0]) * (K - centre) + torch.stack([x[1], x[2], torch.zeros((), dtype=x.dtype)])
        return ((camera.project(p)[0] - uv) * w.sqrt()[:, None]).reshape(-1)

    for _ in range(iterations):
        J = torch.autograd.functional.jacobian(residual, x)
        r = residual(x)
        step = torch.linalg.lstsq(J, -r[:, None]).solution[:, 0]
        x = x + step
        if float(step.abs().max()) < 1e-8:
            break
    s = float(torch.exp(x[0]))
    c = centre.numpy()
    translation = (float(x[1]) - s * c[0], float(x[2]) - s * c[1], -s * c[2])
    return Normalisation(scale=s, translation=translation)
