"""Reading scan mesh files: OBJ (with MTL materials, UV textures or vertex colours) and PLY.

A small OBJ reader of our own rather than trimesh's: it keeps the file's vertex numbering, gives
per-face-corner UVs directly (trimesh splits vertices at UV seams and returns one geometry per
material) and names the file and line in every error. Used by `refu.data.scans`.
"""

from __future__ import annotations

import io
import re
import warnings
from pathlib import Path

import numpy as np

from refu.data.mesh import TexturedMesh, load_ply, sample_texture


def load_mesh_file(path: str | Path) -> tuple[TexturedMesh, str, list[str]]:
    """A scan file in its own units/axes: ``(mesh, colour, notes)`` with colour "texture", "vertex" or
    "baked" (several materials sampled into vertex colours). Errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"mesh file {path} is missing")
    if path.suffix.lower() == ".ply":
        mesh = load_ply_checked(path)
        if len(mesh.faces) == 0:
            raise ValueError(f"{path}: PLY has no faces (a point cloud?); scans must be triangle meshes")
        return mesh, "vertex", []
    if path.suffix.lower() == ".obj":
        return _load_obj(path)
    raise ValueError(f"{path}: unsupported mesh format (use .obj or .ply)")


def load_ply_checked(path: Path) -> TexturedMesh:
    try:
        return load_ply(path)
    except FileNotFoundError:
        raise FileNotFoundError(f"mesh file {path} is missing") from None
    except Exception as e:  # trimesh raises many types on damaged files
        raise ValueError(f"{path}: could not read this PLY: {e}. It may be truncated or corrupt; re-export it "
                         f"as a PLY with finite vertices and per-vertex colours") from None


def _parse_numbers(lines: list[bytes], what: str, path: Path, min_cols: int) -> np.ndarray:
    try:
        values = np.loadtxt(io.BytesIO(b"\n".join(lines)), dtype=np.float64, ndmin=2)
    except ValueError as e:
        raise ValueError(f"{path}: bad {what} lines ({e}); the file looks truncated or corrupt") from None
    if values.shape[1] < min_cols:
        raise ValueError(f"{path}: {what} lines have {values.shape[1]} numbers, need {min_cols}")
    return values


def _load_obj(path: Path) -> tuple[TexturedMesh, str, list[str]]:
    data = path.read_bytes().replace(b"\t", b" ").replace(b"\\\r\n", b" ").replace(b"\\\n", b" ")
    v_lines, vt_lines, f_lines, f_info, mtllibs, materials = [], [], [], [], [], []
    material = -1
    for number, line in enumerate(data.splitlines(), 1):
        head = line[:2]
        if head == b"v ":
            v_lines.append(line[2:])
        elif head == b"vt":
            vt_lines.append(line[3:])
        elif head == b"f ":
            f_lines.append(line[2:])
            f_info.append((number, len(v_lines), len(vt_lines), material))
        elif line.startswith(b"usemtl"):
            name = line[6:].strip().decode("utf-8", "replace")
            if name not in materials:
                materials.append(name)
            material = materials.index(name)
        elif line.startswith(b"mtllib"):
            mtllibs.append(line[6:].strip().decode("utf-8", "replace"))
    if not v_lines or not f_lines:
        raise ValueError(f"{path}: no {'vertices' if not v_lines else 'faces'} found; the file is truncated or "
                         f"not a mesh")
    vertex_data = _parse_numbers(v_lines, "vertex (v)", path, 3)
    vertices = vertex_data[:, :3]
    if not np.isfinite(vertices).all():
        bad = int(np.flatnonzero(~np.isfinite(vertices).all(1))[0]) + 1
        raise ValueError(f"{path}: vertex {bad} is NaN or inf; repair or re-export the scan")
    uvs = _parse_numbers(vt_lines, "texture (vt)", path, 2)[:, :2] if vt_lines else np.zeros((0, 2))
    faces, face_uv, face_material, face_line = _triangulate(f_lines, np.array(f_info, dtype=np.int64), path,
                                                            len(vertices), len(uvs))
    colors = None
    if vertex_data.shape[1] in (6, 7):  # "v x y z r g b": 0-1 floats, or 0-255 when any exceeds 1
        colors = vertex_data[:, 3:6] / (255.0 if vertex_data[:, 3:6].max() > 1.0 else 1.0)
    lib = _read_mtllibs(path, mtllibs, {materials[i] for i in np.unique(face_material) if i >= 0})
    return _colour_obj(path, vertices, faces, colors, uvs, face_uv, face_material, materials, lib)


def _triangulate(f_lines, info, path, n_vertices, n_uvs):
    """Fan-triangulate face lines: (faces (F, 3), face_uv (F, 3) or None, material (F,), line (F,))."""
    corner_lists = [line.split() for line in f_lines]
    counts = np.array([len(c) for c in corner_lists], dtype=np.int64)
    if counts.min() < 3:
        raise ValueError(f"{path}: face on line {info[np.argmin(counts), 0]} has fewer than 3 corners; the file "
                         f"looks truncated or corrupt")
    tokens = b" ".join(b" ".join(c) for c in corner_lists).replace(b"//", b"/0/")
    slashes = tokens.split(b" ", 1)[0].count(b"/")
    try:
        with warnings.catch_warnings():  # older numpy warns (and stops early) on a bad token
            warnings.simplefilter("ignore", DeprecationWarning)
            fields = np.fromstring(tokens.replace(b"/", b" "), dtype=np.int64, sep=" ") if slashes <= 2 else None
    except ValueError:
        fields = None
    if fields is None or fields.size != counts.sum() * (slashes + 1):
        raise ValueError(f"{path}: face corners do not all have one form (v, v/vt, v//vn, v/vt/vn): the file "
                         f"looks truncated or corrupt (mixed face formats are not supported); re-export it")
    fields = fields.reshape(-1, slashes + 1)
    line_of_corner = np.repeat(np.arange(len(counts)), counts)

    def resolve(idx, n_before, n_total, what):
        out = np.where(idx > 0, idx - 1, n_before[line_of_corner] + idx)
        bad = (idx == 0) | (out < 0) | (out >= n_total)
        if bad.any():
            line = info[line_of_corner[np.argmax(bad)], 0]
            raise ValueError(f"{path}: face on line {line} refers to a {what} that does not exist (the file "
                             f"defines {n_total}); it looks truncated or corrupt")
        return out

    v_idx = resolve(fields[:, 0], info[:, 1], n_vertices, "vertex")
    has_uv = slashes >= 1 and bool((fields[:, 1] != 0).all())
    uv_idx = resolve(fields[:, 1], info[:, 2], n_uvs, "texture coordinate") if has_uv else None
    n_tri = counts - 2
    tri_line = np.repeat(np.arange(len(counts)), n_tri)
    j = np.arange(n_tri.sum()) - np.repeat(np.cumsum(n_tri) - n_tri, n_tri) + 1
    first = (np.cumsum(counts) - counts)[tri_line]
    corners = np.stack([first, first + j, first + j + 1], axis=1)
    return (v_idx[corners], None if uv_idx is None else uv_idx[corners], info[tri_line, 3], info[tri_line, 0])


def _read_mtllibs(obj_path: Path, mtllibs: list[str], used: set[str]) -> dict[str, tuple]:
    """Material name -> (Kd rgb or None, texture (H, W, 3) or None) for the materials faces use."""
    lib: dict[str, tuple] = {}
    for name in mtllibs:
        mtl_path = obj_path.parent / name.replace("\\", "/")
        if not mtl_path.is_file():
            raise FileNotFoundError(f"{mtl_path} is missing (named by 'mtllib' in {obj_path}); put the MTL beside "
                                    f"the OBJ or remove the line")
        current = None
        for line in mtl_path.read_text(errors="replace").replace("\t", " ").splitlines():
            parts = line.strip().split()
            if not parts:
                continue
            if parts[0] == "newmtl":
                current = " ".join(parts[1:])
                lib[current] = [None, None]
            elif current is not None and parts[0] == "Kd" and len(parts) >= 4:
                lib[current][0] = np.array([float(x) for x in parts[1:4]], dtype=np.float32)
            elif current is not None and parts[0] == "map_Kd" and current in used:
                tex_path = mtl_path.parent / _map_file(parts[1:]).replace("\\", "/")
                if not tex_path.is_file():
                    raise FileNotFoundError(f"texture {tex_path} is missing (map_Kd of material {current!r} in "
                                            f"{mtl_path}); put it beside the MTL or fix the map_Kd line")
                lib[current][1] = read_texture(tex_path)
    return {k: tuple(v) for k, v in lib.items()}


def _map_file(args: list[str]) -> str:
    """The file name of a ``map_Kd [-options] file`` line (option values skipped)."""
    fixed = {"-blendu": 1, "-blendv": 1, "-bm": 1, "-boost": 1, "-cc": 1, "-clamp": 1, "-imfchan": 1, "-mm": 2,
             "-texres": 1}
    i = 0
    while i < len(args) - 1 and (args[i] in fixed or args[i] in ("-o", "-s", "-t")):
        if args[i] in fixed:
            i += 1 + fixed[args[i]]
            continue
        i, n = i + 1, 3  # -o/-s/-t take one to three numbers
        while n and i < len(args) - 1 and re.fullmatch(r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?", args[i]):
            i, n = i + 1, n - 1
    return " ".join(args[i:])


def read_texture(path: str | Path) -> np.ndarray:
    """An image file as an ``(H, W, 3)`` float32 sRGB texture in [0, 1] (8- or 16-bit; grey and alpha
    handled), row 0 at the top."""
    import cv2

    # IMREAD_UNCHANGED also skips EXIF rotation: UVs address the pixels as stored.
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ValueError(f"{path}: OpenCV could not read this texture (corrupt or unsupported format)")
    scale = {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0}.get(image.dtype, 1.0)
    image = image.astype(np.float32) / scale
    if image.ndim == 2:
        image = image[:, :, None]
    image = np.repeat(image, 3, axis=2) if image.shape[2] == 1 else image[:, :, 2::-1]  # BGR(A) -> RGB
    return np.ascontiguousarray(np.clip(image, 0.0, 1.0))


def _colour_obj(path, vertices, faces, colors, uvs, face_uv, face_material, materials, lib):
    """Choose the colour source: one texture with UVs, else the OBJ's vertex colours, else every
    material (texture or Kd) baked to vertex colours."""
    used_idx = [int(i) for i in np.unique(face_material)]
    used = [materials[i] if i >= 0 else None for i in used_idx]
    notes = [f"usemtl {n!r} is not defined in the MTL files" for n in used if n is not None and n not in lib]
    textured = [n for n in used if n in lib and lib[n][1] is not None]
    if len(used) == 1 and textured and face_uv is not None:
        face_uvs = uvs[face_uv].astype(np.float32)
        return TexturedMesh(vertices, faces, face_uvs=face_uvs, texture=lib[used[0]][1]), "texture", notes
    if colors is not None:
        if textured:
            notes.append("several materials or missing UVs: used the OBJ's vertex colours, not the textures")
        return TexturedMesh(vertices, faces, vertex_colors=colors), "vertex", notes
    corner = np.zeros(faces.shape + (3,), dtype=np.float32)
    for m, idx in zip(used, used_idx):
        kd, tex = lib.get(m, (None, None))
        sel = face_material == idx
        if tex is not None and face_uv is not None:
            corner[sel] = sample_texture(tex, uvs[face_uv[sel]].reshape(-1, 2)).reshape(-1, 3, 3)
        elif kd is not None:
            corner[sel] = kd
        else:
            raise ValueError(f"{path}: faces using material {m!r} have no colour (no texture with UVs, no Kd, no "
                             f"vertex colours); add a texture or vertex colours")
    sums = np.zeros((len(vertices), 3))
    counts = np.zeros(len(vertices))
    np.add.at(sums, faces.reshape(-1), corner.reshape(-1, 3))
    np.add.at(counts, faces.reshape(-1), 1.0)
    notes.append(f"{len(used)} material(s) baked to vertex colours (one texture per OBJ is kept as a texture; "
                 f"here colour detail finer than the vertex spacing is lost)")
    return TexturedMesh(vertices, faces, vertex_colors=sums / np.maximum(counts, 1.0)[:, None]), "baked", notes
