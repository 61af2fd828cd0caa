"""refu-train's options are generated from the run configs' fields (``refu.scripts.options``): every field
a subcommand exposes is an option with the field's default and docstring, and parses back to the field."""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import pytest

from refu.scripts.options import add_options, field_docs, options_from
from refu.scripts.train import (BODY_OPTIONS, FIELD_OPTIONS, FIELD_RECIPE_OPTIONS, RECIPE_OPTIONS, REFINE_OPTIONS,
                                REFINE_RECIPE_OPTIONS, build_parser, recipe_overrides)
from refu.training.body import BodyRunConfig
from refu.training.field import FieldRunConfig
from refu.training.field_config import FieldTrainingConfig
from refu.training.recipe import RecipeConfig
from refu.training.recipes import recipe
from refu.training.refine_config import RefineTrainingConfig
from refu.training.refine import RefineRunConfig


@dataclass(frozen=True)
class _Example:
    path: Path
    """Where it goes (``reST`` markup is dropped)."""
    count: int | None = None
    """How many (None: all)."""
    kind: Literal["a", "b"] = "a"
    """Which kind."""
    keep: bool = True
    """Keep it."""
    more: tuple[Path, ...] = ()
    """More paths."""


def test_each_field_becomes_a_typed_option_with_its_docstring():
    parser = argparse.ArgumentParser()
    add_options(parser, _Example, [f.name for f in dataclasses.fields(_Example)], flags={"path": "--to"})
    args = parser.parse_args(["--to", "x", "--count", "3", "--kind", "b", "--no-keep", "--more", "p", "--more", "q"])
    assert options_from(args, _Example, ("path", "count", "kind", "keep", "more")) == {
        "path": Path("x"), "count": 3, "kind": "b", "keep": False, "more": (Path("p"), Path("q"))}
    defaults = options_from(parser.parse_args(["--to", "x"]), _Example, ("count", "kind", "keep", "more"))
    assert defaults == {"count": None, "kind": "a", "keep": True, "more": ()}
    assert field_docs(_Example)["count"] == "How many (None: all)."
    text = parser.format_help()
    assert "Where it goes (reST markup is dropped)." in text and "(default: a)" in text
    with pytest.raises(SystemExit):
        parser.parse_args([])  # a field without a default is required


@pytest.mark.parametrize("stage,cls,names", [("initial", FieldRunConfig, FIELD_OPTIONS),
                                             ("refine", RefineRunConfig, REFINE_OPTIONS),
                                             ("body", BodyRunConfig, BODY_OPTIONS),
                                             ("all", RecipeConfig, RECIPE_OPTIONS)])
def test_subcommand_defaults_are_the_run_configs(stage, cls, names):
    argv = [stage] if stage == "all" else [stage, "--data", "d", "--out", "o"]
    got = options_from(build_parser().parse_args(argv), cls, names)
    fields = {f.name: f.default for f in dataclasses.fields(cls)}
    # The field stages size workers and cached subjects to the machine by default (None); refine's --from
    # is checked with advice by the command, not by argparse.
    cli_defaults = {"workers": None, "cache_subjects": None} if cls is FieldRunConfig else {}
    for name in names:
        if name in ("data", "out") and stage != "all":
            continue
        want = cli_defaults.get(name, fields[name])
        assert got[name] == (None if fields[name] is dataclasses.MISSING else want), name


def test_recipe_options_override_the_presets_numbers_and_default_to_them(capsys):
    parser = build_parser()
    args = parser.parse_args(["fusion", "--data", "d", "--out", "o", "--preset", "test"])
    assert recipe_overrides(args, "fusion") is None  # the run takes the preset's recipe
    assert options_from(args, FieldTrainingConfig, FIELD_RECIPE_OPTIONS) == dict.fromkeys(FIELD_RECIPE_OPTIONS)
    args = parser.parse_args(["fusion", "--data", "d", "--out", "o", "--preset", "test", "--lr", "1e-3",
                              "--lr-schedule", "cosine", "--batch-size", "1", "--n-rays", "64"])
    assert recipe_overrides(args, "fusion") == dataclasses.replace(recipe("test").fusion, lr=1e-3, batch_size=1,
                                                                   lr_schedule="cosine", n_rays=64)
    args = parser.parse_args(["refine", "--data", "d", "--out", "o", "--preset", "demo", "--ema-half-life", "0"])
    assert recipe_overrides(args, "refine") == dataclasses.replace(recipe("demo").refine, ema_half_life=0.0)
    assert set(REFINE_RECIPE_OPTIONS) <= {f.name for f in dataclasses.fields(RefineTrainingConfig)}
    with pytest.raises(SystemExit):
        parser.parse_args(["initial", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "training numbers: override the preset's recipe" in text and "--lr LR Adam learning rate." in text


def test_refine_loss_weights_override_the_recipes_and_keep_the_others():
    parser = build_parser()
    base = recipe("demo").refine
    args = parser.parse_args(["refine", "--data", "d", "--out", "o", "--preset", "demo"])
    assert recipe_overrides(args, "refine") is None
    args = parser.parse_args(["refine", "--data", "d", "--out", "o", "--preset", "demo", "--adv-weight", "0",
                              "--feature-match-weight", "0", "--ema-half-life", "0", "--l2-weight", "50"])
    got = recipe_overrides(args, "refine")
    assert got == dataclasses.replace(base, ema_half_life=0.0,
                                      losses=dataclasses.replace(base.losses, adv=0.0, feature_match=0.0, l2=50.0))
    assert got.losses.l1 == base.losses.l1 == 10.0 and got.losses.adv_warmup == base.losses.adv_warmup
    args = parser.parse_args(["refine", "--data", "d", "--out", "o", "--preset", "demo", "--l1-weight", "-1"])
    with pytest.raises(ValueError, match="l1 must be a finite number >= 0"):
        recipe_overrides(args, "refine")
