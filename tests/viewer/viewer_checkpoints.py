"""Untrained viewer-test checkpoints (the viewer's plumbing does not depend on what the networks learned)."""

from __future__ import annotations

import dataclasses

import torch

from refu.checkpoint import StageState, save_checkpoint
from refu.fields import ImplicitField
from refu.refine.generator import RefineGenerator


def untrained_checkpoint(path, p):
    """An untrained checkpoint of preset ``p`` with all three stages at ``path``, queried in large chunks."""
    torch.manual_seed(0)
    p = dataclasses.replace(p, field=dataclasses.replace(p.field, chunk=1 << 16),
                            renderer=dataclasses.replace(p.renderer, chunk_rays=4096))
    stages = {}
    for stage in ("initial", "fusion"):
        net = ImplicitField(p.field_config(stage))
        stages[stage] = StageState.from_module(net, config=net.config, info={"steps": 0})
    stages["refine"] = StageState.from_module(RefineGenerator(p.refine), config=p.refine, info={"steps": 0})
    meta = {"preset": p.name, "preset_config": dataclasses.asdict(p), "provenance": {"data": "untrained"}}
    return save_checkpoint(path, stages=stages, meta=meta)
