"""Checkpoint and training-state I/O: config round trips, pickle-free nested state, bit-exact resume, RNG
restore, atomic writes under failure and SIGKILL, and the errors for wrong or damaged files."""

from __future__ import annotations

import json
import math
import random
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save_file
from torch import nn

from refu.cameras import Camera
from refu.checkpoint import (CheckpointError, StageState, atomic_write, capture_rng, config_from_dict,
                             config_to_dict, flatten_state, load_checkpoint, load_into, load_training_state,
                             git_revision, provenance, restore_rng, save_checkpoint, save_training_state,
                             training_state_path, unflatten_state)
from refu.nets.hourglass import HourglassConfig, StackedHourglass
from refu.nets.implicit_mlp import ImplicitMLPConfig
from refu.rendering.volume import VolumeRendererConfig


@dataclass(frozen=True)
class ExampleStageConfig:
    """A nested config shaped like a stage's: component configs, a tuple, a Literal, optionals."""

    encoder: HourglassConfig = HourglassConfig.test()
    renderer: VolumeRendererConfig = VolumeRendererConfig.test()
    camera: Camera = Camera()
    mode: Literal["occupancy", "density"] = "occupancy"
    sizes: tuple[int, ...] = (4, 8)
    note: str | None = None
    weights: dict[str, float] = field(default_factory=lambda: {"volume": 1.0})


# ------------------------------------------------------------------------------------------ configs
def test_nested_config_survives_json_with_tuples_literals_and_nones():
    config = ExampleStageConfig(encoder=replace(HourglassConfig.demo(), norm="batch"),
                                renderer=replace(VolumeRendererConfig.demo(), background=None),
                                camera=Camera(model="orthographic", yaw=30.0), mode="density", sizes=(1, 2, 3),
                                note="x", weights={"volume": 0.5, "color": 2.0})
    data = json.loads(json.dumps(config_to_dict(config)))
    assert data["encoder"]["stem_channels"] == [32, 64]
    rebuilt = config_from_dict(ExampleStageConfig, data)
    assert rebuilt == config
    assert isinstance(rebuilt.encoder.stem_channels, tuple) and isinstance(rebuilt.renderer.background_keys, tuple)
    assert rebuilt.renderer.background is None
    default = config_from_dict(ExampleStageConfig, json.loads(json.dumps(config_to_dict(ExampleStageConfig()))))
    assert default == ExampleStageConfig() and default.renderer.background == (1.0, 1.0, 1.0)


def test_missing_keys_take_defaults_and_ints_pass_for_floats():
    assert config_from_dict(HourglassConfig, {"channels": 64}) == HourglassConfig(channels=64)
    assert config_from_dict(ExampleStageConfig, {"camera": {"distance": 20}}).camera == Camera(distance=20.0)
    assert isinstance(config_from_dict(Camera, {"distance": 20}).distance, float)


@pytest.mark.parametrize("data, words", [
    ({"encoder": {"chanels": 64}}, ["ExampleStageConfig.encoder", "'chanels'", "HourglassConfig"]),
    ({"colour": 1}, ["'colour'", "ExampleStageConfig"]),
    ({"mode": "sdf"}, ["ExampleStageConfig.mode", "'sdf'", "'occupancy'"]),
    ({"encoder": {"stem_channels": [8]}}, ["stem_channels", "2 entries"]),
    ({"encoder": {"norm": "layer"}}, ["encoder.norm", "'layer'"]),
    ({"encoder": {"channels": "64"}}, ["encoder.channels", "int"]),
    ({"renderer": {"background": "white"}}, ["renderer.background"]),
    ({"encoder": {"channels": 6}}, ["ExampleStageConfig.encoder", "HourglassConfig rejected", "multiples of 4"]),
])
def test_bad_config_values_name_the_key_and_the_class(data, words):
    with pytest.raises(ValueError) as e:
        config_from_dict(ExampleStageConfig, data)
    for w in words:
        assert w in str(e.value), (w, str(e.value))


def test_a_required_field_without_a_value_is_named():
    with pytest.raises(ValueError, match="'in_features'.*ImplicitMLPConfig"):
        config_from_dict(ImplicitMLPConfig, {"hidden": [8]})
    assert config_from_dict(ImplicitMLPConfig, {"in_features": 7, "hidden": [8]}) == ImplicitMLPConfig(7, (8,))


def test_config_to_dict_rejects_what_json_cannot_hold():
    with pytest.raises(TypeError, match="ExampleStageConfig.note"):
        config_to_dict(ExampleStageConfig(note=object()))  # type: ignore[arg-type]


# ------------------------------------------------------------------------------------ nested state
def test_flatten_round_trips_types_keys_and_tensors():
    value = {"a": (1, 2.5, None, True, "s", -0.0), 3: [torch.arange(3), torch.tensor(1.5, dtype=torch.float64)],
             (1, "x"): {"big": 2**80, "neg": -(2**70), "inf": float("-inf"), "nan": float("nan")},
             "nested": [(), [], {}], "k.with.dots": torch.ones(2, 2, dtype=torch.bfloat16),
             "k": {"with": {"dots": torch.zeros(1)}}}
    tensors, skeleton = flatten_state(value)
    assert all(isinstance(t, torch.Tensor) for t in tensors.values()) and len(tensors) == 4  # dotted keys collide
    back = unflatten_state(tensors, json.loads(json.dumps(skeleton, allow_nan=False)))
    assert back["a"] == value["a"] and isinstance(back["a"], tuple) and math.copysign(1, back["a"][5]) == -1
    assert list(back) == ["a", 3, (1, "x"), "nested", "k.with.dots", "k"]
    assert torch.equal(back[3][0], value[3][0]) and back[3][1].dtype == torch.float64
    d = back[(1, "x")]
    assert d["big"] == 2**80 and d["neg"] == -(2**70) and d["inf"] == float("-inf") and math.isnan(d["nan"])
    assert back["nested"] == [(), [], {}] and back["k.with.dots"].dtype == torch.bfloat16
    assert torch.equal(back["k"]["with"]["dots"], torch.zeros(1))


def test_flatten_names_the_path_of_what_it_cannot_save():
    with pytest.raises(TypeError, match=r"optimizers\.adam\.fn.*function"):
        flatten_state({"optimizers": {"adam": {"fn": lambda: 0}}})
    with pytest.raises(TypeError, match="array"):
        flatten_state({"a": np.zeros(3)})
    tensors, skeleton = flatten_state({"a": torch.zeros(1)})
    with pytest.raises(CheckpointError, match="missing"):
        unflatten_state({}, skeleton)
    with pytest.raises(CheckpointError, match="not in the skeleton"):
        unflatten_state({**tensors, "b": torch.zeros(1)}, skeleton)


def _train(model, optimizer, scheduler, steps, data_rng):
    for _ in range(steps):
        x = torch.as_tensor(data_rng.standard_normal((16, 4)), dtype=torch.float32)
        loss = (model(x) - torch.randn(16, 1)).square().mean()  # torch's global RNG feeds the target and dropout
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        scheduler.step()


def _setup(seed):
    torch.manual_seed(seed)
    model = nn.Sequential(nn.Linear(4, 16), nn.Dropout(0.2), nn.ReLU(), nn.Linear(16, 1))
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-2, betas=(0.8, 0.95))
    return model, optimizer, torch.optim.lr_scheduler.StepLR(optimizer, step_size=3, gamma=0.5)


def test_resume_from_saved_state_continues_bit_identically(tmp_path):
    n = 10
    model, optimizer, scheduler = _setup(0)
    data = np.random.default_rng(7)
    _train(model, optimizer, scheduler, n, data)

    model_b, optimizer_b, scheduler_b = _setup(0)
    data_b = np.random.default_rng(7)
    _train(model_b, optimizer_b, scheduler_b, n // 2, data_b)
    path = save_training_state(tmp_path / "run" / "state.safetensors", step=n // 2, optimizers={"adam": optimizer_b},
                               schedulers={"lr": scheduler_b}, models={"net": model_b},
                               rng=capture_rng(numpy_generators={"data": data_b}), extra={"epoch": 2})
    torch.randn(100)  # move every generator on, as a fresh process would differ
    data_c = np.random.default_rng(123)

    state = load_training_state(path)
    assert state.step == n // 2 and state.extra == {"epoch": 2}
    saved = optimizer_b.state_dict()
    got = state.optimizers["adam"]
    assert list(got["state"]) == list(saved["state"]) and all(isinstance(k, int) for k in got["state"])
    assert got["param_groups"] == saved["param_groups"] and got["param_groups"][0]["betas"] == (0.8, 0.95)
    for k, s in saved["state"].items():
        assert set(got["state"][k]) == set(s)
        for name, t in s.items():
            assert torch.equal(got["state"][k][name], t) and got["state"][k][name].dtype == t.dtype
    model_c, optimizer_c, scheduler_c = _setup(99)  # different initial weights
    load_into(model_c, state.models["net"])
    optimizer_c.load_state_dict(state.optimizers["adam"])
    scheduler_c.load_state_dict(state.schedulers["lr"])
    restore_rng(state.rng, numpy_generators={"data": data_c})
    _train(model_c, optimizer_c, scheduler_c, n - n // 2, data_c)

    for (name, a), b in zip(model.named_parameters(), model_c.parameters()):
        assert torch.equal(a, b), name
    assert scheduler_c.get_last_lr() == scheduler.get_last_lr()


def test_restore_rng_repeats_every_generator_draw():
    gens = {"a": np.random.default_rng(1), "b": np.random.Generator(np.random.Philox(5))}
    gens["a"].random(3)
    random.random()
    state = capture_rng(numpy_generators=gens)
    tensors, skeleton = flatten_state(state)  # through JSON: PCG64's 128-bit ints and python's tuple survive
    state = unflatten_state(tensors, json.loads(json.dumps(skeleton)))

    def draw():
        return (torch.rand(4), random.random(), np.random.random(2), np.random.randn(), gens["a"].random(2),
                gens["b"].integers(0, 10**9, 3))

    first = draw()
    restore_rng(state, numpy_generators=gens)
    second = draw()
    assert torch.equal(first[0], second[0]) and first[1] == second[1] and first[3] == second[3]
    for a, b in zip(first[2::2], second[2::2]):
        assert np.array_equal(a, b)
    assert np.array_equal(first[5], second[5])
    with pytest.raises(ValueError, match=r"\['a', 'b'\].*\['a'\]"):
        restore_rng(state, numpy_generators={"a": gens["a"]})


# ------------------------------------------------------------------------------------- checkpoints
def _two_stage_checkpoint(path):
    torch.manual_seed(0)
    encoder = StackedHourglass(HourglassConfig.test())
    head = nn.Linear(3, 2)
    stages = {"initial": StageState.from_module(encoder, config=HourglassConfig.test(),
                                                info={"steps": 1500, "metrics": {"iou": 0.91234}}),
              # "w_view" shares w's memory, which safetensors refuses: the writer copies it
              "body": StageState(state_dict={"w": head.weight, "w_view": head.weight[0], "b": head.bias},
                                 config={"kind": "linear"}, info={"steps": 20})}
    meta = {"preset": "test", "camera": Camera(model="orthographic"),
            "normalisation": {"scale": 1.1, "translation": (0.0, 0.1, 0.0)},
            "provenance": provenance(data="synthetic: 4 subjects, seed 3", metrics={"psnr_back": 21.5})}
    return encoder, stages, save_checkpoint(path, stages=stages, meta=meta)


def test_checkpoint_round_trip_with_some_stages(tmp_path):
    encoder, stages, path = _two_stage_checkpoint(tmp_path / "ckpt.safetensors")
    with safe_open(str(path), "pt") as f:
        assert sorted({k.split(".")[0] for k in f.keys()}) == ["body", "initial"]
        doc = json.loads(f.metadata()["refu"])
    assert doc["format"] == "refu.checkpoint/1" and doc["stages"]["initial"]["info"]["steps"] == 1500
    assert doc["camera"]["model"] == "orthographic" and doc["provenance"]["created"]

    ckpt = load_checkpoint(path)
    assert ckpt.has("initial") and ckpt.has("body") and not ckpt.has("fusion")
    assert ckpt.missing() == ["refine", "fusion"] and ckpt.missing(["initial", "body"]) == []
    assert config_from_dict(HourglassConfig, ckpt.stages["initial"].config) == HourglassConfig.test()
    assert config_from_dict(Camera, ckpt.meta["camera"]) == Camera(model="orthographic")
    body = ckpt.stages["body"].state_dict
    assert torch.equal(body["w_view"], stages["body"].state_dict["w"][0]) and torch.equal(body["b"], stages["body"].state_dict["b"])
    fresh = StackedHourglass(HourglassConfig.test())
    assert load_into(fresh, ckpt.stages["initial"]).missing == ()
    x = torch.rand(1, 3, 32, 32)
    encoder.eval(), fresh.eval()
    with torch.no_grad():
        assert all(torch.equal(a, b) for a, b in zip(encoder(x), fresh(x)))

    text = ckpt.describe()
    for words in ("preset test", "initial: 1,500 steps", "iou 0.9123", "refine: missing", "fusion: missing",
                  "body: 20 steps", "synthetic: 4 subjects", "psnr_back 21.5"):
        assert words in text, (words, text)
    only = load_checkpoint(path, stages=["initial", "fusion"])
    assert list(only.stages) == ["initial"] and only.available == ("initial", "body")
    assert "body: in the file, not loaded" in only.describe() and only.missing(["body"]) == ["body"]


def test_load_into_names_missing_unexpected_and_mismatched_keys():
    stage = StageState.from_module(nn.Sequential(nn.Linear(3, 4), nn.Linear(4, 2)))
    other = nn.Sequential(nn.Linear(3, 5), nn.Linear(5, 2), nn.Linear(2, 1))
    with pytest.raises(CheckpointError) as e:
        load_into(other, stage, name="stage 'initial'")
    msg = str(e.value)
    assert "stage 'initial' does not match Sequential" in msg
    assert "0.weight: stored (4, 3), module (5, 3)" in msg and "missing keys (2): 2.weight, 2.bias" in msg
    target = nn.Sequential(nn.Linear(3, 4), nn.Linear(4, 2), nn.Linear(2, 1))
    with pytest.raises(CheckpointError, match=r"missing keys \(2\)"):
        load_into(target, stage)
    report = load_into(target, stage, strict=False)
    assert report.missing == ("2.weight", "2.bias") and report.unexpected == ()
    assert torch.equal(target[0].weight, stage.state_dict["0.weight"])
    smaller = nn.Sequential(nn.Linear(3, 4))
    with pytest.raises(CheckpointError, match=r"unexpected keys \(2\): 1.weight, 1.bias"):
        load_into(smaller, stage)
    assert load_into(smaller, stage, strict=False).unexpected == ("1.weight", "1.bias")


def test_wrong_files_give_clear_errors(tmp_path):
    _, _, good = _two_stage_checkpoint(tmp_path / "good.safetensors")
    data = good.read_bytes()
    cases = {"random.bin": (bytes(range(256)) * 4, "not a safetensors file"),
             "text.txt": (b"hello, this is text\n" * 10, "not a safetensors file"),
             "empty": (b"", "not a safetensors file"),
             "zip.pt": (b"PK\x03\x04" + bytes(100), "torch.save/pickle"),
             "half.safetensors": (data[: len(data) // 2], "truncated"),
             "header.safetensors": (data[:40], "truncated"),
             "eight.safetensors": (data[:8], "truncated")}
    for name, (content, words) in cases.items():
        (tmp_path / name).write_bytes(content)
        with pytest.raises(CheckpointError, match=words):
            load_checkpoint(tmp_path / name)
    save_file({"x": torch.zeros(2)}, str(tmp_path / "plain.safetensors"), metadata={"format": "pt"})
    with pytest.raises(CheckpointError, match=r"this is not a refu checkpoint: .*\['format'\]"):
        load_checkpoint(tmp_path / "plain.safetensors")
    for doc, words in ((lambda d: d.update(format="refu.checkpoint/2"), "refu.checkpoint/2, newer.*update refu"),
                       (lambda d: d["stages"]["body"].update(tensors=5), "'body' lists 5 tensors, the file holds 3"),
                       (lambda d: d["stages"].pop("body"), "'body.b' belongs to no stage")):
        with safe_open(str(good), "pt") as f:
            tensors, meta = {k: f.get_tensor(k) for k in f.keys()}, json.loads(f.metadata()["refu"])
        doc(meta)
        save_file(tensors, str(tmp_path / "edited.safetensors"), metadata={"refu": json.dumps(meta)})
        with pytest.raises(CheckpointError, match=words):
            load_checkpoint(tmp_path / "edited.safetensors")
    state = save_training_state(training_state_path(good), step=3, optimizers={})
    assert state.name == "good.training.safetensors"
    with pytest.raises(CheckpointError, match="holds a training state, not a checkpoint .*load_training_state"):
        load_checkpoint(state)
    with pytest.raises(CheckpointError, match="holds a checkpoint, not a training state"):
        load_training_state(good)


def test_save_rejects_bad_input_before_touching_the_old_file(tmp_path):
    _, stages, path = _two_stage_checkpoint(tmp_path / "c.safetensors")
    before = path.read_bytes()
    for kwargs, error in ((dict(meta={"provenance": {"when": object()}}), TypeError),
                          (dict(meta={"format": "x"}), ValueError),
                          (dict(stages={"Initial": stages["body"]}), ValueError),
                          (dict(stages={}), ValueError)):
        with pytest.raises(error):
            save_checkpoint(path, **{"stages": stages, **kwargs})
    assert path.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["c.safetensors"]


# ------------------------------------------------------------------------------------ atomic writes
def test_a_writer_failing_midway_leaves_the_previous_file(tmp_path):
    _, stages, path = _two_stage_checkpoint(tmp_path / "c.safetensors")
    before = path.read_bytes()

    def partial(tmp):
        tmp.write_bytes(before[: len(before) // 3])
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_write(path, partial)
    assert path.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["c.safetensors"]
    assert load_checkpoint(path).has("initial")


CHILD = """
import sys, torch
from refu.checkpoint import StageState, save_checkpoint, save_training_state
out = sys.argv[1]
step = 0
while True:
    step += 1
    print(f"begin {step}", flush=True)
    w = torch.full((4_000_000,), float(step))
    save_checkpoint(out + "/c.safetensors", stages={"initial": StageState({"w": w}, info={"steps": step})})
    save_training_state(out + "/c.training.safetensors", step=step, optimizers={"o": {"m": w}})
"""


def _save_loop_killed(run, kill_in):
    """Start CHILD in ``run``, SIGKILL it as soon as a temporary file named ``kill_in...`` appears in save 3."""
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(run)], stdout=subprocess.PIPE, text=True)
    try:
        for line in child.stdout:
            if line.strip() == "begin 3":
                break
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not any(p.name.startswith(kill_in) for p in run.iterdir()):
            time.sleep(0.0005)
        child.send_signal(signal.SIGKILL)
    finally:
        child.kill()
        child.wait(timeout=30)
        child.stdout.close()


@pytest.mark.parametrize("kill_in", [".c.safetensors.", ".c.training.safetensors."])
def test_sigkill_during_saves_never_corrupts_the_latest_files(tmp_path, kill_in):
    for attempt in range(3):  # a loaded machine may deschedule us until the write is over: try again
        run = tmp_path / str(attempt)
        run.mkdir()
        _save_loop_killed(run, kill_in)
        ckpt = load_checkpoint(run / "c.safetensors")
        step = ckpt.stages["initial"].info["steps"]
        assert step in (2, 3)
        assert torch.equal(ckpt.stages["initial"].state_dict["w"], torch.full((4_000_000,), float(step)))
        state = load_training_state(run / "c.training.safetensors")
        assert state.step in (2, 3) and state.optimizers["o"]["m"][0] == state.step
        if any(p.name.startswith(kill_in) and p.name.endswith(".tmp") for p in run.iterdir()):
            break  # the kill landed inside the write: its half-written temporary file is still there
    else:
        pytest.fail("no kill landed inside a write in 3 attempts")


def test_merge_combines_stages_later_wins_and_refuses_mixed_presets(tmp_path, capsys):
    from refu.checkpoint import merge_checkpoints
    from refu.scripts.ckpt import main

    def save(name, stages, preset="demo"):
        path = tmp_path / name
        save_checkpoint(path, stages={s: StageState.from_module(nn.Linear(2, 2)) for s in stages},
                        meta={"preset": preset})
        return path

    a, b = save("a.safetensors", ["initial", "refine"]), save("b.safetensors", ["fusion", "refine"])
    merged = merge_checkpoints([a, b], tmp_path / "m.safetensors")
    got = load_checkpoint(merged)
    assert sorted(got.stages) == ["fusion", "initial", "refine"]
    later = load_checkpoint(b).stages["refine"].state_dict
    assert all(torch.equal(got.stages["refine"].state_dict[k], later[k]) for k in later)
    assert sorted(got.meta["provenance"]["merged_from"]) == [str(a), str(b)]
    assert got.meta["provenance"]["merged_by"] == git_revision()  # which code merged (None outside git)
    with pytest.raises(CheckpointError, match="different presets"):
        merge_checkpoints([a, save("c.safetensors", ["fusion"], preset="paper")], tmp_path / "x.safetensors")
    with pytest.raises(ValueError, match="must not be one of its inputs"):
        merge_checkpoints([a, b], a)
    assert main(["merge", str(a), str(b), "--out", str(merged)]) == 2  # exists: not overwritten
    assert "--overwrite" in capsys.readouterr().err
    assert main(["info", str(merged)]) == 0 and "fusion" in capsys.readouterr().out



def test_merge_take_picks_each_stage_from_its_file_whatever_the_order(tmp_path, capsys):
    from refu.scripts.ckpt import main

    def save(name, stages, preset="test", views=2):
        """A checkpoint of tiny stages whose weights say which file they are from (all equal to ``fill``)."""
        fill = float(len(list(tmp_path.iterdir())) + 1)
        path = tmp_path / name
        modules = {s: nn.Linear(2, 2) for s in stages}
        for m in modules.values():
            nn.init.constant_(m.weight, fill)
        save_checkpoint(path, stages={s: StageState.from_module(m) for s, m in modules.items()},
                        meta={"preset": preset, "preset_config": {"views": views}})
        return path, fill

    demo, d = save("demo.safetensors", ["initial", "refine", "fusion", "body"])
    sides, r = save("sides.safetensors", ["initial", "refine", "fusion", "body"])  # carries demo's other stages
    four, f = save("four.safetensors", ["initial", "refine", "fusion", "body"], views=4)
    out = tmp_path / "out.safetensors"
    # demo last among the inputs: without --take its refine and fusion would win
    assert main(["merge", "--out", str(out), "--take", f"fusion={four}", "--take", f"refine={sides}", str(sides),
                 str(four), str(demo)]) == 0
    info = capsys.readouterr().out
    got = load_checkpoint(out)
    weight = {s: float(got.stages[s].state_dict["weight"][0, 0]) for s in got.stages}
    assert weight == {"initial": d, "refine": r, "fusion": f, "body": d}
    assert got.meta["preset_config"] == {"views": 4}  # --take fusion takes its file's preset configuration
    assert got.meta["provenance"]["stage_sources"] == {"initial": str(demo), "refine": str(sides),
                                                       "fusion": str(four), "body": str(demo)}
    assert f"refine: steps unknown, 6 values; from {sides}" in info
    assert f"fusion: steps unknown, 6 values; from {four}" in info
    assert main(["info", str(out)]) == 0 and f"initial: steps unknown, 6 values; from {demo}" in capsys.readouterr().out

    # positional inputs are optional when --take gives every stage; the meta is then the last --take's
    only = tmp_path / "only.safetensors"
    assert main(["merge", "--out", str(only), "--take", f"refine={sides}", "--take", f"initial={demo}"]) == 0
    capsys.readouterr()
    got = load_checkpoint(only)
    assert sorted(got.stages) == ["initial", "refine"] and got.meta["preset_config"] == {"views": 2}
    assert float(got.stages["refine"].state_dict["weight"][0, 0]) == r

    lacking, _ = save("lacking.safetensors", ["initial"])
    other, _ = save("other.safetensors", ["fusion"], preset="demo")
    for argv, words in [
        (["--take", f"colour={sides}", str(demo)], "unknown stage 'colour'"),
        (["--take", f"fusion={lacking}", str(demo)], "has no fusion stage (it has: initial)"),
        (["--take", f"refine={sides}", "--take", f"refine={four}", str(demo)], "taken twice"),
        (["--take", f"fusion={other}", str(demo)], "different presets"),
        (["--take", f"{sides}", str(demo)], "expected STAGE=FILE"),
        ([], "needs input checkpoints"),
    ]:
        assert main(["merge", "--out", str(tmp_path / "bad.safetensors"), *argv]) == 2, argv
        err = capsys.readouterr().err
        assert words in err and err.count("\n") == 1, (argv, err)
    assert not (tmp_path / "bad.safetensors").exists()
    assert main(["merge", "--out", str(only), "--take", f"refine={sides}"]) == 2
    assert "exists; pass --overwrite" in capsys.readouterr().err
    assert main(["merge", "--out", str(only), "--overwrite", "--take", f"fusion={four}"]) == 0
    assert sorted(load_checkpoint(only).stages) == ["fusion"]


# ------------------------------------------------------- building modules from a checkpoint (issue 21)
def _field_stage(**changes):
    from refu.fields import FieldConfig, ImplicitField

    config = FieldConfig.test()
    net = ImplicitField(config)
    stage = StageState.from_module(net, config=replace(config, **changes))
    return stage, lambda: ImplicitField(config_from_dict(FieldConfig, stage.config))


def test_build_checked_loads_a_stage_whose_config_fits():
    from refu.checkpoint import build_checked

    stage, factory = _field_stage()
    net = build_checked(factory, stage, name="initial stage")
    assert all(torch.equal(net.state_dict()[k], v) for k, v in stage.state_dict.items())
    assert next(net.parameters()).device.type == "cpu"


def test_a_config_sized_beyond_its_tensors_is_refused_before_anything_is_allocated():
    from refu.checkpoint import build_checked

    stage, factory = _field_stage(mlp_hidden=(200_000,) * 4)  # ~120 G values, ~480 GB of float32
    devices = []

    def spy():
        net = factory()
        devices.append(next(net.parameters()).device.type)
        return net

    with pytest.raises(CheckpointError, match="does not fit its tensors.*nothing was allocated.*config implies"):
        build_checked(spy, stage, name="initial stage")
    assert devices == ["meta"]  # built only on the meta device


def test_a_config_the_module_rejects_and_oversized_buffers_are_checkpoint_errors():
    from refu.checkpoint import MAX_UNSTORED_VALUES, build_checked

    def bad():
        raise ValueError("chunk must be positive, got 0")

    with pytest.raises(CheckpointError, match="recorded config is invalid.*chunk must be positive"):
        build_checked(bad, StageState(state_dict={}), name="initial stage")

    class Table(nn.Module):  # a buffer that is not stored, recomputed at construction
        def __init__(self, n):
            super().__init__()
            self.register_buffer("table", torch.zeros(n), persistent=False)

    assert build_checked(lambda: Table(16), StageState(state_dict={}), name="s").table.shape == (16,)
    with pytest.raises(CheckpointError, match="the config implies .* values, the file stores 0"):
        build_checked(lambda: Table(MAX_UNSTORED_VALUES + 1), StageState(state_dict={}), name="s")


def test_loaded_weights_do_not_change_when_the_file_is_rewritten_in_place(tmp_path):
    """safetensors maps the file; the checkpoint's tensors must not follow a later in-place rewrite of it."""
    path, other = tmp_path / "a.safetensors", tmp_path / "b.safetensors"
    save_checkpoint(path, stages={"initial": StageState({"w": torch.zeros(4096)}, info={"steps": 1})})
    save_checkpoint(other, stages={"initial": StageState({"w": torch.ones(4096)}, info={"steps": 2})})
    loaded = load_checkpoint(path).stages["initial"].state_dict["w"]
    with open(other, "rb") as src, open(path, "r+b") as dst:  # what cp does: same file, new bytes
        dst.write(src.read())
    assert load_checkpoint(path).stages["initial"].state_dict["w"].sum().item() == 4096  # the file did change
    assert loaded.sum().item() == 0
