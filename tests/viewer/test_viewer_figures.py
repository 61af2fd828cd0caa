"""scripts/make_viewer_figures.py without a browser: which split of a data folder the data pictures take
(``refu_viewer.snapshot.data_split``) and the command line's checks."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

from refu_viewer.snapshot import data_split

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "make_viewer_figures.py"


def load_script():
    spec = importlib.util.spec_from_file_location("make_viewer_figures", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def data_folder(root: Path, splits: dict | None) -> Path:
    root.mkdir(parents=True)
    if splits is not None:
        (root / "index.json").write_text(json.dumps({"format": "refu.synth/1", "splits": splits}))
    return root


def test_auto_split_prefers_held_out_subjects(tmp_path):
    both = data_folder(tmp_path / "both", {"train": ["subject_00000"], "test": ["subject_00001"]})
    held_out = data_folder(tmp_path / "held_out", {"train": [], "test": ["subject_00000"]})
    train_only = data_folder(tmp_path / "train_only", {"train": ["subject_00000"], "test": []})
    no_index = data_folder(tmp_path / "no_index", None)
    assert data_split(both) == "test"
    assert data_split(held_out) == "test"
    assert data_split(train_only) == "train"
    assert data_split(no_index) is None  # a folder without splits: every subject
    assert data_split(both, "train") == "train"  # asked for: kept


def test_command_line(tmp_path):
    script = load_script()
    data = data_folder(tmp_path / "data", {"test": ["subject_00000"]})
    o = script.parse_args(["--data", str(data), "--out", str(tmp_path / "docs")])
    assert o.figures == script.FIGURES and o.split == "auto" and o.subject == 0 and o.data == data
    o = script.parse_args(["--only", "body_fit", "--data", str(tmp_path / "absent")])
    assert o.figures == ("body_fit",)  # the body pictures need no data folder
    for bad in (["--only", "body_fit,turntable"], ["--only", ","], ["--subject", "-1", "--data", str(data)],
                ["--only", "distance", "--data", str(tmp_path / "absent")]):
        with pytest.raises(SystemExit):
            script.parse_args(bad)
