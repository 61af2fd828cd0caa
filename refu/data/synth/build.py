"""Build one synthetic clothed subject: sample, solidify on a voxel grid, mesh, colour, normalise.

Geometry happens on a metric grid (``voxel_size`` metres, 6 mm by default) around the posed body:
the body's winding-number occupancy gives a signed distance field (two Euclidean distance
transforms, lightly smoothed); each layer (garment, hair, shoes) lowers that field by its thickness
inside its coverage, looked up at the nearest body vertex, plus wrinkle noise evaluated at the
voxel's rest-pose position (inverse skinning through the nearest vertex's blended transform);
skirts, long hair and buns add analytic solids in the pelvis' or head's rest frame. The union is
meshed by marching cubes at 0, so the surface is watertight. Each vertex then takes the colour of the
layer whose field is lowest there (the outermost), from `refu.data.textures` at its rest position.
Opt-in accessories (a backpack: `refu.data.synth.accessories`) come from their own random stream, so a
subject built without them is the same as before they existed.

Versions (``synth_version``, recorded in each subject's ``meta.json`` and the folder's ``index.json``):

- **1** (until the eleventh session): the rest-pose position of a vertex came from inverting Anny's
  blended vertex transforms, which at the rest pose are not the identity but a shift of about
  (0, +21.4, +2.7) cm (std ~1 cm) from the rest mesh the garments, landmarks and colours are laid out
  on. Every landmark-placed texture therefore sat ~21 cm too low on the body: chest logos on the belly,
  the mouth and eye details off the face, shoe laces and soles off the shoes. The geometry (coverage per
  body vertex) was right. Kept so that folders made with it (the bundled checkpoint's training data)
  can be made again exactly.
- **2** (the default): each vertex's inverse transform is corrected so the body's own vertices map onto
  the rest mesh exactly, and everything near them keeps its offset; textures sit where they are drawn.
  The wrinkles' noise, sampled at the same rest positions, is sampled elsewhere than in version 1, so the
  surface differs by its wrinkles (the same garments, pose and body).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy import ndimage
from scipy.spatial import cKDTree

from refu.body.anny_backend import AnnyBody
from refu.body.frames import fit_normalisation
from refu.body.model import BodyParams
from refu.body.sampling import sample_body
from refu.body.voxelize import winding_volume
from refu.data import textures as tx
from refu.data.mesh import TexturedMesh
from refu.data.synth.accessories import (DEFAULT_KINDS, Accessories, backpack_colors, hood_colors, hood_layer,
                                         hood_sdf, pack_sdf, sample_accessories, strap_layer)
from refu.data.synth.garments import (Outfit, garment_layer, hair_layer, sample_outfit, shoe_layer,
                                      smoothstep)
from refu.data.synth.distance import grid_band_distance
from refu.data.synth.noise import fractal_noise
from refu.data.synth.regions import PARTS, BodyRegions, body_regions

SYNTH_VERSION = 2
"""The version new subjects are built with (module docstring)."""
SYNTH_VERSIONS = (1, 2)


@dataclass(frozen=True, eq=False)
class SyntheticSubject:
    """A clothed subject in the world box with its exact body parameters."""

    subject_id: str
    mesh: TexturedMesh
    """Normalised into the world box, vertex colours."""
    body: BodyParams
    """The body underneath, with the same normalisation."""
    meta: dict
    """Seed, garments, heights in cm, cm_per_unit, pose name... (JSON-serialisable)."""


@dataclass(frozen=True, eq=False)
class _Posed:
    vertices: np.ndarray  # (V, 3) metres, our axes
    faces: np.ndarray
    inv_vertex_T: np.ndarray  # (V, 4, 4) posed -> rest

    def T_posed_rest(self, rest: np.ndarray, select: np.ndarray) -> np.ndarray:
        """(4, 4) rigid rest -> posed transform that best fits the selected vertices (Kabsch):
        the frame a skirt hangs in (hips) or hair sits in (head)."""
        a, b = rest[select], self.vertices[select]
        ca, cb = a.mean(0), b.mean(0)
        U, _, Vt = np.linalg.svd((a - ca).T @ (b - cb))
        d = np.sign(np.linalg.det(Vt.T @ U.T))
        R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, cb - R @ ca
        return T


def _pose_body(model: AnnyBody, params: BodyParams, rest_vertices: np.ndarray | None = None) -> _Posed:
    """The posed body and its per-vertex posed -> rest transforms. With ``rest_vertices`` (the rest mesh
    that the regions and landmarks come from; synth version 2) each transform's translation is corrected
    so that it maps its own posed vertex onto that rest vertex exactly; without (version 1) Anny's
    inverted blended transforms as they are, ~21 cm off that rest mesh (module docstring)."""
    with torch.no_grad():
        t = model.forward_params([params])
    posed = t.vertices[0].double().numpy()
    inv_v = torch.linalg.inv(t.vertex_transforms[0].double()).numpy()
    if rest_vertices is not None:
        inv_v[:, :3, 3] += np.asarray(rest_vertices, np.float64) - _apply(inv_v, posed)
    return _Posed(posed, model.faces, inv_v)


def _apply(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Points (N, 3) through (4, 4) or per-point (N, 4, 4) transforms."""
    if T.ndim == 2:
        return p @ T[:3, :3].T + T[:3, 3]
    return np.einsum("nij,nj->ni", T[:, :3, :3], p) + T[:, :3, 3]


def build_subject(model: AnnyBody, seed: int, *, subject_id: str | None = None,
                  voxel_size: float = 0.006, accessory_rate: float = 0.0,
                  accessory_kinds=DEFAULT_KINDS, synth_version: int = SYNTH_VERSION) -> SyntheticSubject:
    """One clothed subject from ``seed`` (everything it draws comes from this seed).

    ``accessory_rate``: the chance of each opt-in accessory of ``accessory_kinds`` (default a backpack; a
    hood too with ``("backpack", "hood")``); 0, the default, draws none and leaves the subject exactly as
    without the option. ``synth_version``: 2 (default) or 1, the textures of earlier folders (module
    docstring)."""
    if synth_version not in SYNTH_VERSIONS:
        raise ValueError(f"synth version must be one of {SYNTH_VERSIONS}, got {synth_version!r}")
    if accessory_rate > 0 and "hood" in accessory_kinds and synth_version < 2:
        raise ValueError("hoods exist from synth version 2 on (version 1 placed their colours 21 cm low)")
    rng = np.random.default_rng(seed)
    pose_name, params = sample_body(rng)
    rest = model.rest(params)
    bone_index, bone_weight = model.vertex_bone_weights
    regions = body_regions(rest.vertices, dict(zip(rest.joint_names, rest.joints)), rest.joint_names,
                           bone_index, bone_weight, dict(zip(rest.keypoint_names, rest.keypoints)))
    outfit = sample_outfit(rng, regions, gender=params.shape["gender"])
    top = _outer_top(outfit)
    extras = sample_accessories(seed, regions, top.look.colors[0] if top else None, rate=accessory_rate,
                                kinds=accessory_kinds)
    posed = _pose_body(model, params, rest.vertices if synth_version >= 2 else None)
    mesh_metric, labels = _solidify(posed, regions, outfit, voxel_size=voxel_size, seed=seed, extras=extras)
    norm = fit_normalisation(mesh_metric.vertices)
    mesh = mesh_metric.transformed(norm.scale, norm.translation)
    sid = subject_id or f"synth_{seed:06d}"
    stature_cm = 100.0 * float(np.ptp(rest.vertices[:, 1]))
    meta = {
        "id": sid, "source": "synthetic", "synth_version": int(synth_version), "seed": int(seed),
        "pose": pose_name, "garments": outfit.names,
        "looks": {g.kind: {"pattern": g.look.pattern, "front": g.look.front_detail, "back": g.look.back_detail}
                  for g in outfit.garments},
        "height_cm": stature_cm, "clothed_height_cm": 100.0 * float(np.ptp(mesh_metric.vertices[:, 1])),
        "cm_per_unit": norm.cm_per_unit, "normalisation": norm.to_dict(), "voxel_size_m": voxel_size,
        "vertices": int(len(mesh.vertices)), "faces": int(len(mesh.faces)),
        "layer_vertex_counts": {k: int(v) for k, v in labels.items()},
    }
    if accessory_rate > 0:  # absent without the option: those subjects' meta stays as it was
        meta["accessory_rate"] = float(accessory_rate)
        meta["accessories"] = extras.names
        if tuple(accessory_kinds) != DEFAULT_KINDS:
            meta["accessory_kinds"] = list(accessory_kinds)
    return SyntheticSubject(sid, mesh, params.with_normalisation(norm), meta)


def _outer_top(outfit: Outfit):
    """The outermost garment over the chest (the last one that is not for the legs), or None."""
    return next((g for g in reversed(outfit.garments) if g.kind not in ("trousers", "jeans", "shorts", "skirt")),
                None)


# ------------------------------------------------------------------------------------ geometry
@dataclass(frozen=True, eq=False)
class _Solid:
    """An analytic solid of one layer, given by a signed distance in a bone's rest frame."""

    layer: str
    T_posed_rest: np.ndarray  # (4, 4) the bone's rest -> posed transform
    lower: np.ndarray  # (3,) rest-frame bounding box
    upper: np.ndarray
    sdf: object  # callable: rest points (N, 3) -> (N,) metres, negative inside

    def posed_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        corners = np.array([[x, y, z] for x in (self.lower[0], self.upper[0]) for y in (self.lower[1], self.upper[1])
                            for z in (self.lower[2], self.upper[2])])
        p = _apply(self.T_posed_rest, corners)
        return p.min(0), p.max(0)


def _solidify(posed: _Posed, regions: BodyRegions, outfit: Outfit, *, voxel_size: float,
              seed: int, extras: Accessories = Accessories()) -> tuple[TexturedMesh, dict[str, int]]:
    h = voxel_size
    v = posed.vertices
    layers = _layers(outfit, regions, extras)  # name -> (coverage (V,), thickness (V,), wrinkle amplitude)
    max_t = max(float(np.max(t * (c > 0))) + amp for c, t, amp in layers.values()) + 2.0 * h
    solids = _solids(outfit, regions, posed, extras)
    lo, hi = v.min(0) - max_t - 2 * h, v.max(0) + max_t + 2 * h
    for solid in solids:
        a, b = solid.posed_bounds()
        lo, hi = np.minimum(lo, a - 2 * h), np.maximum(hi, b + 2 * h)
    dims = np.ceil((hi - lo) / h).astype(int) + 1  # (nx, ny, nz)
    shape = (int(dims[2]), int(dims[1]), int(dims[0]))
    occ = winding_volume(v, posed.faces, resolution=shape, lower=lo, voxel_size=h) >= 1

    # Exact-sign, sub-voxel signed distance near the body: distance to the mesh (one-ring closest
    # points), signed by the winding occupancy, only in a band found on a 2x coarser grid.
    band = _band(occ, max_t / h, coarse=2)
    pts = lo + 0.5 * h + h * band[:, ::-1]
    signed, nv = grid_band_distance(v, posed.faces, band, occ, lower=lo, voxel_size=h)
    index = tuple(band.T)
    far = np.float32(max_t + 4 * h)
    sdf = np.where(occ, -far, far).astype(np.float32)
    sdf[index] = signed
    rest_pts = _apply(posed.inv_vertex_T[nv], pts)
    wrinkles = 0.7 * fractal_noise(rest_pts, period=0.045, seed=seed, octaves=2, anisotropy=(2.5, 1.0, 2.5)) \
        + 0.3 * fractal_noise(rest_pts, period=0.08, seed=seed + 7, octaves=2)

    # Layers stack inner to outer: where a layer covers one below it, it stays at least 2.5 mm
    # above it whatever the wrinkles do, so hems are clean lines and the outer garment shows.
    fields: dict[str, np.ndarray] = {"skin": sdf}
    band_sdf = sdf[index]
    under = np.zeros(len(band))
    for name, (cov, thick, amp) in layers.items():
        c = cov[nv]
        offset = c * thick[nv] + c ** 3 * amp * wrinkles  # wrinkles fade out before the hem
        offset = np.where(c > 0.5, np.maximum(offset, under + 0.0025 * c), offset)
        under = np.maximum(under, np.where(c > 0.5, offset, 0.0))
        f = np.full(shape, np.inf, dtype=np.float32)
        f[index] = np.where(c > 1e-3, band_sdf - offset, np.inf)
        fields[name] = f
    for solid in solids:
        a, b = solid.posed_bounds()
        i0 = np.clip(np.floor((a - lo) / h).astype(int), 0, dims - 1)
        i1 = np.clip(np.ceil((b - lo) / h).astype(int) + 1, 1, dims)
        sl = (slice(i0[2], i1[2]), slice(i0[1], i1[1]), slice(i0[0], i1[0]))
        iz, iy, ix = np.meshgrid(*(np.arange(s.start, s.stop) for s in sl), indexing="ij")
        q = _apply(np.linalg.inv(solid.T_posed_rest), lo + 0.5 * h + h * np.stack([ix, iy, iz], -1).reshape(-1, 3))
        target = fields[solid.layer]
        target[sl] = np.minimum(target[sl], solid.sdf(q).reshape(iz.shape).astype(np.float32))

    union = np.minimum.reduce(list(fields.values()))
    from skimage.measure import marching_cubes

    padded = np.pad(-union, 1, constant_values=-1.0)  # positive inside; closed at the grid border
    verts, faces, _, _ = marching_cubes(padded, level=0.0)
    verts = (verts - 1.0)[:, ::-1] * h + lo + 0.5 * h  # (iz, iy, ix) -> metres (x, y, z)
    # skimage orients faces for (z, y, x) index space with values growing inwards; reading the axes back
    # as (x, y, z) mirrors space and with it the winding, which turns out outward here (tested).
    mesh_verts = verts.astype(np.float64)

    # Which layer each vertex belongs to: the outermost one whose solid reaches the vertex.
    coords = ((mesh_verts - lo - 0.5 * h) / h)[:, ::-1].T
    names = list(fields)
    at = np.stack([ndimage.map_coordinates(np.where(np.isfinite(fields[n]), fields[n], far), coords, order=1,
                                           mode="nearest") for n in names])
    reaches = at <= np.minimum(at.min(0), 0.0) + 0.001
    label = len(names) - 1 - np.argmax(reaches[::-1], axis=0)
    _, nearest = cKDTree(v).query(mesh_verts, workers=-1)
    rest_mesh = _apply(posed.inv_vertex_T[nearest], mesh_verts)
    eyeball = regions.part[nearest] == PARTS.index("eye")
    colors = _colours(label, names, rest_mesh, outfit, regions, eyeball, extras)
    counts = {n: int((label == i).sum()) for i, n in enumerate(names)}
    return TexturedMesh(mesh_verts, faces, vertex_colors=colors), counts


def _band(occ: np.ndarray, reach: float, coarse: int = 2) -> np.ndarray:
    """Voxel indices (M, 3) within ``reach`` voxels outside the solid or 2 voxels inside it."""
    pad = [(0, (-n) % coarse) for n in occ.shape]
    blocks = np.pad(occ, pad).reshape(occ.shape[0] // coarse + bool(pad[0][1]), coarse,
                                      occ.shape[1] // coarse + bool(pad[1][1]), coarse,
                                      occ.shape[2] // coarse + bool(pad[2][1]), coarse)
    any_in = blocks.any(axis=(1, 3, 5))
    all_in = blocks.all(axis=(1, 3, 5))
    near = ndimage.distance_transform_edt(~any_in) <= reach / coarse + 1.8
    deep = ndimage.binary_erosion(all_in, iterations=1, border_value=0)
    cells = near & ~deep
    fine = np.repeat(np.repeat(np.repeat(cells, coarse, 0), coarse, 1), coarse, 2)
    return np.argwhere(fine[: occ.shape[0], : occ.shape[1], : occ.shape[2]])


def _layers(outfit: Outfit, regions: BodyRegions,
            extras: Accessories = Accessories()) -> dict[str, tuple[np.ndarray, np.ndarray, float]]:
    out: dict[str, tuple[np.ndarray, np.ndarray, float]] = {}
    for g in outfit.garments:
        cov, thick = garment_layer(g, regions)
        out[g.kind] = (cov, thick, g.wrinkle)
    if extras.hood is not None:  # over every garment, under a backpack's straps
        hood = extras.hood
        where = regions.is_part("torso", "neck") & (regions.rest[:, 1] > hood.string_end - 0.03)
        over = max((float(np.max(t[where] * (c[where] > 0.5))) for c, t, _ in out.values()), default=0.0)
        cov, thick = hood_layer(hood, regions, over)
        out["hood"] = (cov, thick, 0.0005)
    if extras.backpack is not None:  # over every garment (the layers stack in this order)
        where = regions.is_part("torso") & (regions.rest[:, 1] > extras.backpack.bottom)  # under the straps
        over = max((float(np.max(t[where] * (c[where] > 0.5))) for c, t, _ in out.values()), default=0.0)
        cov, thick = strap_layer(extras.backpack, regions, over)
        out["backpack"] = (cov, thick, 0.0005)
    cov, thick = shoe_layer(outfit.shoes, regions)
    out["shoes"] = (cov, thick, 0.0008)
    cov, thick = hair_layer(outfit.hair, regions)
    out["hair"] = (cov, thick, 0.004 if outfit.hair.style != "buzz" else 0.0005)
    return out


def _solids(outfit: Outfit, regions: BodyRegions, posed: _Posed,
            extras: Accessories = Accessories()) -> list[_Solid]:
    """Skirt cones (pelvis rest frame), long-hair curtains and buns (head rest frame), a hood and a backpack
    (upper torso rest frame)."""
    lm = regions.landmarks
    rest = regions.rest
    out: list[_Solid] = []
    hood = extras.hood
    if hood is not None:
        sdf, lower, upper = hood_sdf(hood)
        upper_torso = regions.is_part("torso") & (rest[:, 1] > hood.bottom - 0.05)
        out.append(_Solid("hood", posed.T_posed_rest(rest, upper_torso), lower, upper, sdf))
    pack = extras.backpack
    if pack is not None:
        sdf, lower, upper = pack_sdf(pack)
        upper_torso = regions.is_part("torso") & (rest[:, 1] > pack.bottom - 0.05)
        out.append(_Solid("backpack", posed.T_posed_rest(rest, upper_torso), lower, upper, sdf))
    skirt = next((g for g in outfit.garments if g.skirt_hem_t > 0), None)
    if skirt is not None:
        top_y = lm.hip_y + (0.06 if skirt.kind == "dress" else 0.03)
        hem_y = lm.hip_y - skirt.skirt_hem_t * (lm.hip_y - lm.ankle_y)
        hips = rest[regions.is_part("torso", "thigh") & (np.abs(rest[:, 1] - lm.hip_y) < 0.04)]
        waist = rest[regions.is_part("torso") & (np.abs(rest[:, 1] - top_y) < 0.02)]
        cx, cz = float(np.median(hips[:, 0])), 0.5 * float(hips[:, 2].min() + hips[:, 2].max())
        pad = 0.008 + skirt.thickness
        a_hip, b_hip = float(np.abs(hips[:, 0] - cx).max()) + pad, 0.5 * float(np.ptp(hips[:, 2])) + pad
        a_top, b_top = float(np.abs(waist[:, 0] - cx).max()) + pad, 0.5 * float(np.ptp(waist[:, 2])) + pad
        hip_y, flare = lm.hip_y, skirt.skirt_flare
        a0, b0 = a_hip, b_hip

        def cone(q: np.ndarray) -> np.ndarray:
            # Waist -> hips: follows the body; below the hips: flares out. Superelliptic section
            # (power 3) so the front of the thighs stays inside.
            up = np.clip((q[:, 1] - hip_y) / max(top_y - hip_y, 1e-3), 0.0, 1.0)
            drop = np.clip(hip_y - q[:, 1], 0.0, None)
            a = a_hip + (a_top - a_hip) * up + flare * drop
            b = b_hip + (b_top - b_hip) * up + 0.7 * flare * drop
            e = (np.abs((q[:, 0] - cx) / a) ** 3 + np.abs((q[:, 2] - cz) / b) ** 3) ** (1.0 / 3.0)
            f = np.maximum.reduce([(e - 1.0) * np.minimum(a, b), q[:, 1] - top_y, hem_y - q[:, 1]])
            theta = np.arctan2(q[:, 0] - cx, q[:, 2] - cz)  # soft folds: a wavy radius towards the hem
            return f - 0.006 * smoothstep(drop / 0.3) * np.sin(9.0 * theta + 2.0 * np.sin(3.0 * theta))

        reach = flare * (hip_y - hem_y) + 0.02
        pelvis = regions.is_part("torso") & (np.abs(rest[:, 1] - lm.hip_y - 0.05) < 0.06)
        out.append(_Solid(skirt.kind, posed.T_posed_rest(rest, pelvis),
                          np.array([cx - a0 - reach, hem_y - 0.01, cz - b0 - reach]),
                          np.array([cx + a0 + reach, top_y + 0.01, cz + b0 + reach]), cone))
    hair = outfit.hair
    if hair.style in ("long", "bun"):
        head = rest[regions.is_part("head")]
        eye_y = 0.5 * (lm.eye_l[1] + lm.eye_r[1])
        at_eyes = head[np.abs(head[:, 1] - eye_y) < 0.03]
        back_z = float(at_eyes[:, 2].min())
        half_w = float(np.abs(at_eyes[:, 0]).max())
        T_head = posed.T_posed_rest(rest, regions.is_part("head"))
        if hair.style == "long":
            y0, y1 = eye_y - hair.length, eye_y + 0.05
            w0, d0 = half_w + 0.012, 0.035

            def curtain(q: np.ndarray) -> np.ndarray:
                # Narrower and thinner towards the ends; a rounded tip.
                s = np.clip((y1 - q[:, 1]) / (y1 - y0), 0.0, 1.0)
                w, d = w0 * (1.0 - 0.45 * s ** 1.5), d0 * (1.0 - 0.5 * s)
                zc = back_z + 0.02 - 0.015 * s
                return np.maximum.reduce([(np.abs(q[:, 0]) / w - 1.0) * w, np.abs(q[:, 2] - zc) - d,
                                          q[:, 1] - y1, y0 - q[:, 1] + 0.02 * (q[:, 0] / w0) ** 2])

            out.append(_Solid("hair", T_head, np.array([-w0, y0 - 0.01, back_z - 0.05]),
                              np.array([w0, y1 + 0.01, back_z + 0.07]), curtain))
        else:
            c = np.array([0.0, eye_y + 0.045, back_z - 0.025])
            out.append(_Solid("hair", T_head, c - 0.05, c + 0.05, lambda q: np.linalg.norm(q - c, axis=1) - 0.045))
    return out


# -------------------------------------------------------------------------------------- colour
def _colours(label: np.ndarray, names: list[str], rest: np.ndarray, outfit: Outfit,
             regions: BodyRegions, eyeball: np.ndarray, extras: Accessories = Accessories()) -> np.ndarray:
    lm = regions.landmarks
    colors = np.zeros((len(label), 3), dtype=np.float32)
    garments = {g.kind: g for g in outfit.garments}
    for i, name in enumerate(names):
        sel = label == i
        if not sel.any():
            continue
        p = rest[sel]
        if name == "skin":
            colors[sel] = tx.skin_colors(outfit.skin, p, lm, eyeball=eyeball[sel])
        elif name == "hair":
            colors[sel] = tx.hair_colors(outfit.hair.look, p, lm)
        elif name == "shoes":
            colors[sel] = tx.shoe_colors(outfit.shoes.look, p, lm)
        elif name == "backpack":
            colors[sel] = backpack_colors(extras.backpack, p, lm)
        elif name == "hood":  # of the outer top's fabric
            colors[sel] = hood_colors(extras.hood, p, lm, tx.garment_colors(_outer_top(outfit).look, p, lm))
        else:
            colors[sel] = tx.garment_colors(garments[name].look, p, lm)
    return colors
