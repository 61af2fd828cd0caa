"""refu-recon from an image file: every output, no overwrite, and clear messages for bad inputs."""

import contextlib
import importlib.util
import json

import cv2
import numpy as np
import pytest
import trimesh

from refu.body.model import BodyParams
from refu.configs import preset
from refu.data.dataset import RefuDataset, sample_config
from refu.scripts.recon import main


@pytest.fixture(scope="module")
def inputs(trained_test_checkpoints, tmp_path_factory):
    import dataclasses

    data = trained_test_checkpoints["data"]
    config = dataclasses.replace(sample_config(preset("test")), source_yaws=(0.0,))
    ds = RefuDataset(data, split="train", config=config, seed=0)
    s = ds.assemble(0)
    folder = tmp_path_factory.mktemp("recon_inputs")
    img = (s.image.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
    cv2.imwrite(str(folder / "person.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    return {"image": folder / "person.png", "body": ds.subjects[0].body_path, "folder": folder,
            "ckpt": trained_test_checkpoints["full"]}


def test_recon_writes_every_output_and_never_overwrites(inputs, tmp_path, capsys):
    out = tmp_path / "out"
    args = [str(inputs["image"]), "--body", str(inputs["body"]), "--ckpt", str(inputs["ckpt"]), "--out", str(out),
            "--resolution", "32"]
    assert main(args) == 0
    for name in ("input.png", "mask.png", "coarse_back.png", "refined_back.png", "warp.png", "warp.npy", "recon.json"):
        assert (out / name).is_file(), name
    doc = json.loads((out / "recon.json").read_text())
    assert doc["settings"]["resolution"] == 32 and set(doc["timings_s"]) >= {"inputs", "body", "meshes"}
    assert any("mask: segmentation" in n for n in doc["notes"])
    for mesh in doc["meshes"]:
        assert (out / f"{mesh}.glb").is_file() and (out / f"{mesh}.ply").is_file()
    assert np.load(out / "warp.npy").shape == (2, 64, 64)
    # The body the meshes stand on: the given one, as --body reads it, and posed in the meshes' frame.
    assert BodyParams.load(out / "body.json") == BodyParams.load(inputs["body"])
    assert doc["body"] == json.loads((out / "body.json").read_text())
    body, initial = trimesh.load(out / "body.ply", process=False), trimesh.load(out / "initial.ply", process=False)
    assert np.abs(body.bounds).max() <= 1.0 and len(body.faces) > 1000
    assert np.abs(body.bounds - initial.bounds).max() < 0.35  # same frame: the surface is a clothed body
    capsys.readouterr()
    assert main(args) == 2 and "--overwrite" in capsys.readouterr().err
    assert main(args + ["--overwrite"]) == 0


def test_exact_takes_the_reference_paths(inputs, tmp_path):
    """--exact: the exact back view and colours queried at every vertex (the twins the pin keeps); the same
    geometry for the initial mesh, recorded in recon.json."""
    runs = {}
    for flag in ([], ["--exact"]):
        out = tmp_path / ("exact" if flag else "default")
        assert main([str(inputs["image"]), "--body", str(inputs["body"]), "--ckpt", str(inputs["ckpt"]),
                     "--out", str(out), "--resolution", "32"] + flag) == 0
        runs[bool(flag)] = (json.loads((out / "recon.json").read_text()),
                            trimesh.load(out / "initial.ply", process=False))
    assert runs[True][0]["settings"]["exact"] is True and runs[False][0]["settings"]["exact"] is False
    assert np.allclose(runs[True][1].vertices, runs[False][1].vertices)


def _write(path, array):
    cv2.imwrite(str(path), array)
    return path


@pytest.mark.parametrize("kind,expect", [
    ("text", "not"), ("truncated", "truncated"), ("tiny", "small"), ("transparent", "transparent"),
    ("empty", "no person"), ("huge", "pixels")])
def test_bad_inputs_give_one_clear_line(inputs, tmp_path, capsys, kind, expect):
    path = tmp_path / "bad.png"
    if kind == "text":
        path.write_text("this is not an image")
    elif kind == "truncated":
        path.write_bytes(inputs["image"].read_bytes()[:300])
    elif kind == "tiny":
        _write(path, np.zeros((1, 1, 3), np.uint8))
    elif kind == "transparent":
        _write(path, np.zeros((64, 64, 4), np.uint8))
    elif kind == "huge":
        _write(path, np.zeros((12000, 12000), np.uint8))
    else:
        _write(path, np.full((64, 64, 3), 255, np.uint8))
    rc = main([str(path), "--body", str(inputs["body"]), "--ckpt", str(inputs["ckpt"]), "--out", str(tmp_path / "o"),
               "--resolution", "32"])
    err = capsys.readouterr().err
    last = [x for x in err.replace("\r", "\n").splitlines() if x.strip()][-1]  # after the cleared progress bar
    assert rc == 2 and last.startswith("refu-recon: ") and "Traceback" not in err
    assert expect in last.lower(), last
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())


def test_a_16_bit_grey_png_is_accepted(inputs, tmp_path):
    grey = cv2.cvtColor(cv2.imread(str(inputs["image"])), cv2.COLOR_BGR2GRAY).astype(np.uint16) * 257
    path = _write(tmp_path / "grey16.png", grey)
    # The colour model, as before MediaPipe checked every image: at 64^2 in grey MediaPipe misses this person.
    assert main([str(path), "--body", str(inputs["body"]), "--ckpt", str(inputs["ckpt"]), "--out", str(tmp_path / "o"),
                 "--resolution", "32", "--segmentation", "colour"]) == 0


# ------------------------------------------------------------------ all-or-nothing outputs (issue 21)
def _args(inputs, out, *extra):
    return [str(inputs["image"]), "--body", str(inputs["body"]), "--ckpt", str(inputs["ckpt"]), "--out", str(out),
            "--resolution", "32", *extra]


def _last_error_line(err):
    return [x for x in err.replace("\r", "\n").splitlines() if x.strip()][-1]


def _leftovers(folder):
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".refu-tmp"))


def test_unwritable_pngs_fail_and_leave_nothing(inputs, tmp_path, capsys, monkeypatch):
    real = cv2.imencode
    monkeypatch.setattr(cv2, "imencode", lambda ext, img: (False, None) if img.ndim == 2 else real(ext, img))
    out = tmp_path / "out"
    assert main(_args(inputs, out)) == 2  # the masks (single-channel PNGs) cannot be encoded
    err = capsys.readouterr().err
    last = _last_error_line(err)
    assert last.startswith("refu-recon: could not write") and "Traceback" not in err and "wrote" not in err
    assert not out.exists() and _leftovers(tmp_path) == []


@contextlib.contextmanager
def _tmpfs(options):
    """A small tmpfs mounted for the test (root only): real ENOSPC and EROFS, which chmod cannot give root."""
    import os
    import subprocess
    import tempfile
    from pathlib import Path

    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    root = Path(tempfile.mkdtemp(prefix="refu-tmpfs-"))
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(root)], capture_output=True, text=True)
    if r.returncode:
        root.rmdir()
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    try:
        yield root
    finally:
        subprocess.run(["umount", str(root)], check=True)
        root.rmdir()


def test_a_really_full_disk_gives_one_line_and_leaves_nothing(inputs, capsys):
    with _tmpfs("size=48k") as disk:
        out = disk / "out"
        assert main(_args(inputs, out)) == 2
        err = capsys.readouterr().err
        assert "disk is full" in _last_error_line(err) and "Traceback" not in err, err[-500:]
        assert list(disk.iterdir()) == []


def test_disk_full_keeps_the_previous_outputs_and_leaves_nothing_behind(inputs, tmp_path, capsys, monkeypatch):
    import errno

    out = tmp_path / "out"
    assert main(_args(inputs, out)) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    import refu.scripts.recon

    def full_disk(path, array):  # a truncated warp.npy, then the disk is full
        path.write_bytes(b"\x93NUMPY" + bytes(100))
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(refu.scripts.recon, "checked_save_npy", full_disk)
    capsys.readouterr()
    assert main(_args(inputs, out, "--overwrite", "--threshold", "0.4")) == 2
    err = capsys.readouterr().err
    assert "disk is full" in _last_error_line(err) and "Traceback" not in err
    assert f"could not write {out / 'warp.npy'}:" in _last_error_line(err)  # the name the user knows
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # the previous run is whole
    assert _leftovers(tmp_path) == []
    monkeypatch.undo()
    assert main(_args(inputs, out, "--overwrite", "--threshold", "0.4")) == 0  # no --overwrite trap either
    assert json.loads((out / "recon.json").read_text())["settings"]["threshold"] == 0.4
    assert _leftovers(tmp_path) == []


@pytest.mark.parametrize("kind", ["file", "under_file", "foreign"])
def test_a_bad_out_is_refused_before_any_work(inputs, tmp_path, capsys, monkeypatch, kind):
    import refu.pipeline

    def no_work(*a, **k):
        raise AssertionError("the reconstruction ran before --out was checked")

    monkeypatch.setattr(refu.pipeline.Reconstructor, "from_checkpoint", no_work)
    (tmp_path / "f").write_text("a file")
    out = {"file": tmp_path / "f", "under_file": tmp_path / "f" / "sub" / "out", "foreign": tmp_path}[kind]
    assert main(_args(inputs, out, "--overwrite")) == 2
    last = _last_error_line(capsys.readouterr().err)
    assert last.startswith("refu-recon: --out") and {"file": "is a file", "under_file": "lies under",
                                                      "foreign": "did not write"}[kind] in last, last
    assert (tmp_path / "f").read_text() == "a file"


def test_a_read_only_folder_is_refused_before_any_work(inputs, tmp_path, capsys, monkeypatch):
    import os

    import refu.pipeline

    def no_work(*a, **k):
        raise AssertionError("the reconstruction ran before --out was checked")

    monkeypatch.setattr(refu.pipeline.Reconstructor, "from_checkpoint", no_work)
    if os.geteuid() == 0:  # root writes through a chmod: a read-only mount really refuses
        context = _tmpfs("size=64k,ro")
    else:
        context = contextlib.nullcontext(tmp_path / "ro")
    with context as folder:
        if os.geteuid() != 0:
            folder.mkdir()
            folder.chmod(0o555)
        assert main(_args(inputs, folder / "sub" / "out")) == 2
        last = _last_error_line(capsys.readouterr().err)
        assert last.startswith("refu-recon: could not write into") and ("read-only" in last or "permission" in last)
        assert list(folder.iterdir()) == []
        if os.geteuid() != 0:
            folder.chmod(0o755)


@pytest.mark.parametrize("threshold", [0.1, 0.9])
def test_any_threshold_works(inputs, tmp_path, threshold):
    out = tmp_path / "out"
    assert main(_args(inputs, out, "--threshold", str(threshold))) == 0
    doc = json.loads((out / "recon.json").read_text())
    assert doc["settings"]["threshold"] == threshold


def test_stale_temporary_folders_of_killed_runs_are_removed(inputs, tmp_path):
    stale = tmp_path / ".out.999999999.abcd1234.refu-tmp"
    stale.mkdir()
    (stale / "warp.npy").write_bytes(b"partial")
    assert main(_args(inputs, tmp_path / "out")) == 0
    assert _leftovers(tmp_path) == [] and (tmp_path / "out" / "recon.json").is_file()


@pytest.mark.parametrize("edit,expect", [
    ("mlp_hidden", "does not fit its tensors"), ("chunk", "chunk must be positive"),
    ("image_size", "image_size must lie in")])
def test_an_edited_checkpoint_is_refused_in_one_line_before_allocation(inputs, tmp_path, capsys, edit, expect):
    import copy

    from refu.checkpoint import StageState, load_checkpoint, save_checkpoint

    ckpt = load_checkpoint(inputs["ckpt"])
    meta = copy.deepcopy(dict(ckpt.meta))
    stages = {k: StageState(state_dict=v.state_dict, config=copy.deepcopy(dict(v.config)), info=v.info)
              for k, v in ckpt.stages.items()}
    if edit == "mlp_hidden":
        stages["initial"].config["mlp_hidden"] = [200_000] * 4  # would ask for ~480 GB
    elif edit == "chunk":
        stages["fusion"].config["chunk"] = 0
    else:
        meta["preset_config"]["image_size"] = 100_000
    edited = save_checkpoint(tmp_path / "edited.safetensors", stages=stages, meta=meta)
    args = _args(inputs, tmp_path / "out")
    args[args.index("--ckpt") + 1] = str(edited)
    assert main(args) == 2
    err = capsys.readouterr().err
    last = _last_error_line(err)
    assert last.startswith(f"refu-recon: {edited}") and expect in last and "Traceback" not in err, last
    assert not (tmp_path / "out").exists() and _leftovers(tmp_path) == []


def test_an_out_given_as_a_link_keeps_the_link(inputs, tmp_path):
    real, link = tmp_path / "real", tmp_path / "link"
    assert main(_args(inputs, real)) == 0
    link.symlink_to(real)
    assert main(_args(inputs, link, "--overwrite", "--threshold", "0.3")) == 0
    assert link.is_symlink() and json.loads((real / "recon.json").read_text())["settings"]["threshold"] == 0.3
    assert _leftovers(tmp_path) == []


# ------------------------------------------------------------------ photos by default, the fitted body (issue 15)
def test_help_lists_every_output_and_the_refusal(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    for name in ("body.json", "body.ply", "refu.body/1", "--body", "recon.json", "warp.npy", "no person",
                 "partial body"):
        assert name in text, name


def test_an_image_with_nobody_is_refused_in_one_line_and_nothing_is_written(inputs, tmp_path, capsys, monkeypatch):
    import refu.inputs.mask

    monkeypatch.setattr(refu.inputs.mask, "mediapipe_available", lambda: True)
    monkeypatch.setattr(refu.inputs.mask, "detect_person", lambda rgb: None)  # MediaPipe sees nobody
    out = tmp_path / "out"
    assert main(_args(inputs, out)) == 2
    err = capsys.readouterr().err
    last = _last_error_line(err)
    assert last.startswith("refu-recon: no person found in") and "--mask" in last and "Traceback" not in err
    assert not out.exists() and _leftovers(tmp_path) == []
    assert main(_args(inputs, out, "--segmentation", "colour")) == 0  # the way on the message offers


@pytest.mark.skipif(importlib.util.find_spec("mediapipe") is None, reason="the photo extra (mediapipe 0.10.14) is "
                    "not installed: pip install -c constraints.txt -e '.[dev,photo]'")
def test_a_photo_of_a_cat_is_refused(inputs, tmp_path, capsys):
    import skimage.data

    cat = _write(tmp_path / "cat.png", cv2.cvtColor(skimage.data.chelsea(), cv2.COLOR_RGB2BGR))
    out = tmp_path / "out"
    assert main([str(cat), "--body", str(inputs["body"]), "--ckpt", str(inputs["ckpt"]), "--out", str(out),
                 "--resolution", "32"]) == 2
    err = capsys.readouterr().err
    last = _last_error_line(err)
    assert last == (f"refu-recon: no person found in {cat}: MediaPipe found nobody in it (full image, padded "
                    "and cropped retries). Give the person's mask with --mask (white = person, same aspect as the image) or an "
                    "RGBA image whose background is transparent; --segmentation colour reconstructs the colour "
                    "model's foreground anyway"), last
    assert not out.exists() and _leftovers(tmp_path) == []


def test_without_mediapipe_refu_recon_still_reconstructs_and_says_so(inputs, tmp_path, capsys, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "mediapipe", None)  # as on an install without the photo extra
    out = tmp_path / "out"
    assert main(_args(inputs, out)) == 0
    doc = json.loads((out / "recon.json").read_text())
    assert doc["mask_source"].startswith("segmentation:") and doc["missing_body_parts"] is None
    assert any("MediaPipe not installed" in n for n in doc["notes"])
    assert "MediaPipe not installed" in capsys.readouterr().out


@pytest.fixture(scope="module")
def estimator_ckpt(trained_test_checkpoints, tmp_path_factory):
    from refu.training.body import BodyRunConfig, train_body

    return train_body(BodyRunConfig(data=trained_test_checkpoints["data"], out=tmp_path_factory.mktemp("body"),
                                    preset="test", steps=2, cache_views=1, init_from=trained_test_checkpoints["full"],
                                    threads=1), progress=False)


def test_the_fitted_body_round_trips_through_body_json(inputs, estimator_ckpt, tmp_path, anny_body):
    first, second = tmp_path / "first", tmp_path / "second"
    common = ["--ckpt", str(estimator_ckpt), "--resolution", "32", "--segmentation", "colour"]
    assert main([str(inputs["image"]), "--out", str(first), *common]) == 0  # body estimated and fitted
    doc = json.loads((first / "recon.json").read_text())
    fitted = BodyParams.load(first / "body.json")
    assert doc["body"] == fitted.to_dict() and doc["body_estimated"] != doc["body"]
    posed = anny_body.pose(fitted)
    np.testing.assert_allclose(trimesh.load(first / "body.ply", process=False).vertices, posed.vertices, atol=1e-5)
    assert main([str(inputs["image"]), "--body", str(first / "body.json"), "--out", str(second), *common]) == 0
    again = json.loads((second / "recon.json").read_text())
    assert again["body"] == doc["body"] and again["body_estimated"] is None
    assert (second / "body.json").read_bytes() == (first / "body.json").read_bytes()
    for mesh in doc["meshes"]:  # the same body gives the same meshes
        a, b = (trimesh.load(d / f"{mesh}.ply", process=False) for d in (first, second))
        assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces), mesh
