"""Inputs the viewer can reconstruct: bundled samples (``assets/samples/<name>/``), subjects of a training-data
folder seen from the source view, the images given on the command line, and browser uploads.

A :class:`Sample` holds what :meth:`refu.pipeline.Reconstructor.reconstruct` takes: an image (a path,
encoded bytes, or a ``(3, S, S)`` tensor already framed at the checkpoint's size S), an optional mask
(path, bytes, or ``(1, S, S)`` tensor for a framed image) and optional body parameters (a ``BodyParams``,
a ``refu.body/1`` JSON path, or a posed ``BodyMesh``). A bundled sample folder holds ``image.(png|jpg|
jpeg|webp)`` and optionally ``mask.png`` and ``body.json``; its name is the folder's.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from refu.body.model import BODY_FORMAT, BodyParams

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".webp")


@dataclass(frozen=True, eq=False)
class Sample:
    """One input to reconstruct."""

    name: str
    """Shown in the samples dropdown and the notifications."""
    image: Any
    """A path, encoded bytes, or a framed ``(3, S, S)`` tensor."""
    mask: Any = None
    """A path, bytes, a ``(1, S, S)`` tensor, or None (alpha channel or segmentation)."""
    body: Any = None
    """``BodyParams``, a ``refu.body/1`` JSON path, an SMPL / SMPL-X parameter file, a posed ``BodyMesh``, or
    None (estimated)."""
    aliases: tuple[tuple[str, str], ...] = ()
    """(text, shown as) pairs for messages about this sample: what the pipeline calls an input it was
    given as bytes or as a server-side copy (``<bytes>``, a temporary path) -> the user's file name."""
    truth: Any = None
    """A :class:`refu_viewer.truth.GroundTruth` (the true surface and back view of a ``--data`` subject), or
    None: the viewer then has no distance colouring or metrics for it."""


def bundled_samples(folder: str | Path) -> list[Sample]:
    """Every sample folder under ``folder`` (sorted by name); an absent folder gives none."""
    root = Path(folder)
    if not root.is_dir():
        return []
    out = []
    for sub in sorted(p for p in root.iterdir() if p.is_dir()):
        images = [sub / f"image{s}" for s in IMAGE_SUFFIXES if (sub / f"image{s}").is_file()]
        if not images:
            continue
        mask = sub / "mask.png"
        body = sub / "body.json"
        out.append(Sample(name=sub.name, image=images[0], mask=mask if mask.is_file() else None,
                          body=body if body.is_file() else None))
    return out


def file_sample(image: str | Path, *, mask: str | Path | None = None, body: str | Path | None = None) -> Sample:
    """The image given on the command line (paths checked here, decoded by the pipeline)."""
    for what, path in (("image", image), ("mask", mask), ("body", body)):
        if path is not None and not Path(path).is_file():
            raise FileNotFoundError(f"--{what} {path}: no such file")
    return Sample(name=Path(image).name, image=Path(image), mask=None if mask is None else Path(mask),
                  body=None if body is None else Path(body))


def dataset_samples(root: str | Path, preset: Any, *, count: int = 4, split: str | None = "train") -> list[Sample]:
    """The first ``count`` subjects of ``split`` (an index.json split; None: every subject) of a ``refu-synth``
    (or scan) folder rendered from yaw 0 at the checkpoint's size, with their ground-truth masks and body
    parameters (framed tensors) and their ground truth (true mesh and back view:
    :class:`refu_viewer.truth.GroundTruth`)."""
    from refu.data.dataset import RefuDataset, sample_config
    from refu_viewer.truth import dataset_truth

    config = dataclasses.replace(sample_config(preset), source_yaws=(0.0,), pitch_range=(0.0, 0.0))
    dataset = RefuDataset(root, split=split, config=config, seed=0, views_per_subject=1)
    out = []
    for i, subject in enumerate(dataset.subjects[:count]):
        sample = dataset.assemble(i)
        out.append(Sample(name=f"{Path(root).name}/{subject.id}", image=sample.image, mask=sample.mask,
                          body=BodyParams.load(subject.body_path), truth=dataset_truth(dataset, i, sample)))
    return out


def uploaded_sample(name: str, image: bytes, *, mask: bytes | None = None, body: bytes | None = None,
                    body_name: str = "body.json", upload_dir: str | Path | None = None,
                    mask_name: str = "mask") -> Sample:
    """A browser upload: encoded image bytes, optional mask bytes and body-parameter bytes. A ``refu.body/1``
    JSON for Anny is parsed here; SMPL / SMPL-X fits (``.npz``, ``.pkl``, or JSON of another backend or with
    raw-fit keys, named by ``body_name``) are written under ``upload_dir`` (a new file, never one the user
    has) and handed to the pipeline by path, which reads them with the smpl extra. Messages about the
    inputs name the uploaded files (:attr:`Sample.aliases`)."""
    if not image:
        raise ValueError(f"{name}: the uploaded image is empty")
    params = None
    aliases = [("<mask bytes>", mask_name), ("<bytes>", name)]
    if body is not None:
        suffix = Path(body_name).suffix.lower()
        if suffix not in (".json", ".npz", ".pkl", ".pickle"):
            raise ValueError(f"the uploaded body parameters {body_name!r} are not .json, .npz or .pkl")
        data = None
        if suffix == ".json":
            try:
                data = json.loads(body.decode("utf-8"))
            except (UnicodeDecodeError, json.JSONDecodeError) as err:
                raise ValueError(f"the uploaded body parameters are not JSON ({err})") from err
        if isinstance(data, dict) and data.get("format") == BODY_FORMAT and data.get("backend", "anny") == "anny":
            params = BodyParams.from_dict(data)
        else:  # an SMPL / SMPL-X fit (or something the pipeline will refuse with its own message)
            if upload_dir is None:
                raise ValueError("SMPL / SMPL-X body uploads need a folder to keep them in (upload_dir)")
            import tempfile

            Path(upload_dir).mkdir(parents=True, exist_ok=True)
            with tempfile.NamedTemporaryFile(dir=upload_dir, prefix="body-", suffix=suffix, delete=False) as f:
                f.write(bytes(body))
            params = Path(f.name)
            aliases.insert(0, (str(params), body_name))
    return Sample(name=name, image=bytes(image), mask=None if mask is None else bytes(mask), body=params,
                  aliases=tuple(aliases))
