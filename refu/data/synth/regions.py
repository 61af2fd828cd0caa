"""Regions and charts of the Anny body that garments are cut from, computed in its rest pose.

Every body vertex gets a part (from its dominant skinning bone) and three chart coordinates that
garment coverage is written in: ``arm_t`` (0 at the shoulder joint, 1 at the wrist, along the rest
arm), ``leg_t`` (0 at the hip joints' height, 1 at the ankles) and the rest-pose height ``y``. The
rest-pose landmarks (neck, waist, hips, knees, eyes, mouth...) are also what the colour functions in
`refu.data.textures` place logos, pockets and faces by.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from refu.data.textures import Landmarks

PARTS = ("torso", "neck", "head", "eye", "upperarm", "lowerarm", "hand", "thigh", "shin", "foot")
"""Coarse body parts, indexed by ``BodyRegions.part``."""


def _part_of_bone(name: str) -> str:
    base = name.split(".")[0]
    if base.startswith(("finger", "metacarpal", "wrist")):
        return "hand"
    if base.startswith("toe") or base == "foot":
        return "foot"
    table = {"upperarm01": "upperarm", "upperarm02": "upperarm", "lowerarm01": "lowerarm",
             "lowerarm02": "lowerarm", "upperleg01": "thigh", "upperleg02": "thigh", "lowerleg01": "shin",
             "lowerleg02": "shin", "neck01": "neck", "neck02": "neck", "neck03": "head", "head": "head",
             "eye": "eye"}
    return table.get(base, "torso")


@dataclass(frozen=True, eq=False)
class BodyRegions:
    """Per-vertex parts and chart coordinates of one body (rest pose, metres, our axes)."""

    part: np.ndarray
    """(V,) int8 index into PARTS."""
    side: np.ndarray
    """(V,) int8: +1 on the body's left (x > 0), -1 on its right."""
    arm_t: np.ndarray
    """(V,) position along the rest arm (0 shoulder, 1 wrist); NaN off the arms."""
    leg_t: np.ndarray
    """(V,) position down the leg (0 hip height, 1 ankle); NaN off the legs."""
    rest: np.ndarray
    """(V, 3) rest-pose vertex positions."""
    landmarks: Landmarks
    """Rest-pose landmarks."""

    def is_part(self, *names: str) -> np.ndarray:
        return np.isin(self.part, [PARTS.index(n) for n in names])


def body_regions(rest_vertices: np.ndarray, joints: dict[str, np.ndarray], bone_names: tuple[str, ...],
                 bone_index: np.ndarray, bone_weight: np.ndarray, keypoints: dict[str, np.ndarray]) -> BodyRegions:
    """Regions of one body from its rest-pose vertices ``(V, 3)``, rest joints by name, skinning
    (bone indices and weights ``(V, K)``) and rest keypoints by COCO name."""
    dominant = bone_index[np.arange(len(bone_index)), np.argmax(bone_weight, axis=1)]
    part_names = np.array([PARTS.index(_part_of_bone(bone_names[b])) for b in range(len(bone_names))], np.int8)
    part = part_names[dominant]
    side = np.where(rest_vertices[:, 0] >= 0, 1, -1).astype(np.int8)
    arm_t = np.full(len(rest_vertices), np.nan)
    for s, tag in ((1, "L"), (-1, "R")):
        shoulder, wrist = joints[f"upperarm01.{tag}"], joints[f"wrist.{tag}"]
        axis = wrist - shoulder
        t = (rest_vertices - shoulder) @ axis / (axis @ axis)
        arm = np.isin(part, [PARTS.index(n) for n in ("upperarm", "lowerarm", "hand")]) & (side == s)
        # Torso vertices around the shoulder also get arm_t (negative) so sleeves join the body smoothly.
        close = np.linalg.norm(rest_vertices - shoulder, axis=1) < 0.12
        near_shoulder = (part == PARTS.index("torso")) & (side == s) & (t > -0.15) & (t < 0.1) & close
        sel = arm | near_shoulder
        arm_t[sel] = t[sel]
    hip_y = 0.5 * (joints["upperleg01.L"][1] + joints["upperleg01.R"][1])
    ankle_y = 0.5 * (joints["foot.L"][1] + joints["foot.R"][1])
    legs = np.isin(part, [PARTS.index(n) for n in ("thigh", "shin", "foot")])
    leg_t = np.where(legs, (hip_y - rest_vertices[:, 1]) / (hip_y - ankle_y), np.nan)

    torso = rest_vertices[part == PARTS.index("torso")]
    # Anny's spine runs spine05 (pelvis) up to spine01 (upper chest): the natural waist sits between
    # spine04 and spine03, the chest (nipple line) a little below spine01.
    chest_y = float(joints["spine01"][1]) - 0.04
    waist_y = 0.5 * float(joints["spine04"][1] + joints["spine03"][1])
    at_chest = torso[np.abs(torso[:, 1] - chest_y) < 0.03]
    head = rest_vertices[part == PARTS.index("head")]
    lm = Landmarks(
        axis_x=0.0, axis_z=float(np.median(at_chest[:, 2])) if len(at_chest) else 0.0,
        neck_y=float(joints["neck01"][1]), chest_y=chest_y, waist_y=waist_y, hip_y=float(hip_y),
        crotch_y=float(hip_y - 0.08), knee_y=float(0.5 * (joints["lowerleg01.L"][1] + joints["lowerleg01.R"][1])),
        ankle_y=float(ankle_y),
        torso_half_width=float(np.abs(at_chest[:, 0]).max()) if len(at_chest) else 0.17,
        torso_half_depth=float(0.5 * np.ptp(at_chest[:, 2])) if len(at_chest) else 0.12,
        eye_l=np.asarray(joints.get("eye.L", keypoints["left_eye"]), dtype=np.float64),
        eye_r=np.asarray(joints.get("eye.R", keypoints["right_eye"]), dtype=np.float64),
        mouth=_mouth(head, keypoints), head_top_y=float(head[:, 1].max()),
        floor_y=float(rest_vertices[part == PARTS.index("foot"), 1].min()),
        arm_l=np.stack([joints[f"{b}.L"] for b in ("upperarm01", "lowerarm01", "wrist")]),
        arm_r=np.stack([joints[f"{b}.R"] for b in ("upperarm01", "lowerarm01", "wrist")]),
        leg_l=np.stack([joints[f"{b}.L"] for b in ("upperleg01", "lowerleg01", "foot")]),
        leg_r=np.stack([joints[f"{b}.R"] for b in ("upperleg01", "lowerleg01", "foot")]),
    )
    return BodyRegions(part=part, side=side, arm_t=arm_t, leg_t=leg_t, rest=rest_vertices, landmarks=lm)


def _mouth(head: np.ndarray, kp: dict[str, np.ndarray]) -> np.ndarray:
    """Front surface point between the lips: below the nose by ~40% of the eye-to-nose drop x 1.6."""
    nose, eye = np.asarray(kp["nose"]), 0.5 * (np.asarray(kp["left_eye"]) + np.asarray(kp["right_eye"]))
    y = nose[1] - 0.9 * max(eye[1] - nose[1], 0.02)
    near = head[(np.abs(head[:, 1] - y) < 0.006) & (np.abs(head[:, 0]) < 0.01)]
    z = float(near[:, 2].max()) if len(near) else float(nose[2] - 0.015)
    return np.array([0.0, y, z])
