"""benchmarks/bench_fourview.py: the bundled 2-view checkpoint expanded to a 4-view one the Reconstructor
loads, whose fusion field answers as the 2-view one, and the masked scores."""

import math
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "benchmarks"))  # the benchmarks are scripts
from bench_fourview import four_view_checkpoint, masked_scores  # noqa: E402


def test_the_expanded_checkpoint_loads_as_4_views_with_the_2_view_answers():
    from refu.checkpoint import load_checkpoint
    from refu.pipeline import Reconstructor

    path = ROOT / "assets" / "demo.safetensors"
    two, four = Reconstructor(load_checkpoint(path)), Reconstructor(four_view_checkpoint(path))
    assert two.target_views() == 1 and four.target_views() == 3
    assert four.fusion.config.mlp.out_features == 9 and four.preset.field.target_views == 3
    g = torch.Generator().manual_seed(0)
    image, volume = torch.rand(1, 3, 256, 256, generator=g), torch.rand(1, 1, 64, 64, 64, generator=g)
    back, cam = torch.rand(1, 3, 256, 256, generator=g), two.camera
    points = torch.rand(1, 300, 3, generator=g) * 1.6 - 0.8
    with torch.no_grad():
        a = two.fusion.query(two.fusion.encode(image, volume, cam, back_image=back, back_camera=cam.with_yaw(180.0)),
                             points)
        sides = torch.rand(1, 2, 3, 256, 256, generator=g)
        b = four.fusion.query(four.fusion.encode(image, volume, cam, back_image=torch.cat([back[:, None], sides], 1),
                                                 back_camera=[cam.with_yaw(y) for y in (180.0, 90.0, 270.0)]), points)
    assert torch.allclose(a.alpha, b.alpha, atol=1e-5) and torch.allclose(a.rgb_composited, b.rgb_composited, atol=1e-5)


def test_masked_scores():
    truth, mask = torch.zeros(3, 4, 4), torch.zeros(1, 4, 4)
    mask[..., :2] = 1
    pred = truth.clone()
    pred[:, :, :2] = 0.1
    pred[:, :, 2:] = 1.0  # outside the mask: not counted
    l1, psnr = masked_scores(pred, truth, mask)
    assert abs(l1 - 0.1) < 1e-6 and abs(psnr - 20.0) < 1e-4
    assert all(math.isnan(v) for v in masked_scores(pred, truth, torch.zeros(1, 4, 4)))
