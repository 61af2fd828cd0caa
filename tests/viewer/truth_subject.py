"""A tiny ``--data``-like subject for the viewer tests: conftest's framed blob with a ground truth (a standing
capsule as the true surface, 100 cm per world unit, the blob mirrored as the true back view), as
:func:`refu_viewer.samples.dataset_samples` attaches to real data subjects."""

from __future__ import annotations

import dataclasses

import numpy as np
import trimesh

from refu.configs import preset
from refu_viewer.samples import Sample
from refu_viewer.truth import GroundTruth

CM_PER_UNIT = 100.0


def true_capsule() -> trimesh.Trimesh:
    capsule = trimesh.creation.capsule(height=1.2, radius=0.25, count=[16, 16])
    capsule.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    return capsule


def with_truth(sample: Sample, *, name: str = "data/blob") -> Sample:
    """``sample`` (a framed 64^2 blob) with a ground truth."""
    capsule = true_capsule()
    camera = preset("test").camera.with_resolution(sample.image.shape[-1]).with_yaw(180.0)
    truth = GroundTruth(subject_id="blob", vertices=capsule.vertices, faces=capsule.faces, cm_per_unit=CM_PER_UNIT,
                        image=sample.image, back_camera=camera, back_image=sample.image.flip(-1).contiguous(),
                        back_mask=sample.mask.flip(-1).contiguous())
    return dataclasses.replace(sample, name=name, truth=truth)
