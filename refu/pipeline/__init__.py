"""The pipeline: one image in, every intermediate of ReFu out (paper 3, 4.2), for ``refu-recon``, the
evaluation protocol and the viewer alike, as a chain of typed stages.

``Reconstructor.from_checkpoint(path)`` loads whichever stages the checkpoint holds (``initial``, ``refine``,
``fusion``, ``body``); ``reconstruct(image, mask=None, body=None)`` composes the stages, each a function from
the immutable records before it to its own (:mod:`refu.pipeline.records`, :mod:`refu.pipeline.stages`):

1. **inputs** -> :class:`FramedInputs`: decode and check the image, find the mask (file, alpha channel, or
   segmentation: MediaPipe's with the ``photo`` extra, the colour models otherwise) and frame the person as
   the training renders are framed (``refu.inputs``);
2. **body** -> :class:`PosedBody`: the given body parameters (refu's or SMPL / SMPL-X) or posed mesh, or the
   checkpoint's estimator followed by body reference optimisation against the initial field and the mask
   (with MediaPipe's keypoints when found; :mod:`refu.pipeline.body`); posed by the body model passed to the
   ``Reconstructor``, voxelised into V_O once;
3. **initial** -> ``FieldQuery``: E_I and E_V encoded; the initial field is then queryable;
4. **back view** -> ``BackView``: the initial field volume-rendered from the back (coarse I'_trg, mask,
   warp f) on the footprint of a quarter-resolution render;
5. **refine** -> :class:`RefinedBack`: the generator's refined back view (noise fixed: deterministic);
6. **fusion** -> ``FieldQuery``: the fusion field on the source image and the refined back view (the coarse
   view if the checkpoint has no refinement stage; said in ``notes``);
7. **meshes** -> ``refu.extraction.surfaces.Surfaces``: coarse-to-fine occupancy grids of both fields and the
   colouring rule of each mesh: **initial** (initial geometry and colour), **refined** (initial geometry,
   coloured from the source image and the refined back view where their cameras see it), **fused**; the
   :class:`Reconstruction` keeps the three meshes at tau and the owner answers any other tau.

The 4-view variant (supplementary C.2; a checkpoint whose fusion field has ``target_views`` 3, or
``ReconstructOptions(views=4)``): stages 4 and 5 also render and refine the left and right views
(``Reconstruction.side_views``), the fusion field is conditioned on all three target views and the refined mesh
is coloured from the source and every refined view.

``Reconstructor.rerun(rec.inputs, body)`` runs stages 2-7 again from kept inputs (the viewer's body edit).
Everything happens in the world box of ``refu.cameras`` with the checkpoint's camera; ``inputs.framing``
maps results back to the input image. Per-vertex gammas: initial (gamma, 1 - gamma) as (source, predicted),
fused (gamma_1, gamma_2, gamma_3) as (source, back, predicted), or (source, back, left, right, predicted) in the
4-view variant; :func:`gamma_rgb` colour-codes them as the
paper's Fig. C (red = predicted colour, green = source image, blue = back view).
"""

from refu.extraction.surfaces import MESH_NAMES
from refu.pipeline.records import (FramedInputs, PosedBody, Reconstruction, ReconstructionError, RefinedBack,
                                   TargetViewRecord, gamma_rgb)
from refu.pipeline.reconstructor import STAGES, Cancelled, Progress, Reconstructor, ReconstructOptions

__all__ = ["MESH_NAMES", "STAGES", "Cancelled", "FramedInputs", "PosedBody", "Progress", "Reconstruction",
           "ReconstructionError", "Reconstructor", "ReconstructOptions", "RefinedBack", "TargetViewRecord", "gamma_rgb"]
