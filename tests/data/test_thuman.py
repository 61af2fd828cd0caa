"""A THUman2.0-layout folder through every command, on a fake release: synthetic subjects posed by a
synthetic SMPL-X model (the box man of ``tests/body/test_smpl_backend.py``, in the official file layout),
written as ``THuman2.0_Release/NNNN/NNNN.obj`` + ``material0.mtl`` + ``material0.jpeg`` with their fits in
``THuman2.0_smplx/NNNN/smplx_param.pkl`` (scan = SMPLX(fit) * scale + translation), and a split file.
``refu-train initial|refine|fusion`` run a few steps with ``--preset test`` and ``refu-eval`` writes its
table; the checkpoints say they were conditioned on SMPL-X."""

from __future__ import annotations

import importlib.util
import json
import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("smplx", reason="SMPL-X fits need the smplx package (pip install 'refu[smpl]')")

from refu.data.dataset import RefuDataset, SampleConfig  # noqa: E402
from refu.data.scans import list_scan_folder  # noqa: E402
from refu.data.thuman import ScanOptions, read_split_file, write_split_file  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")
IDS = ("0000", "0001", "0002")


def _box_man(backend: str) -> dict:
    path = Path(__file__).parents[1] / "body" / "test_smpl_backend.py"
    spec = importlib.util.spec_from_file_location("smpl_box_man", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.box_man(backend)


def _fit(k: int) -> dict:
    rng = np.random.default_rng(k)
    pose = np.zeros(63)
    pose[[47, 50]] = (-1.1, 1.1)  # shoulders (joints 16, 17) about z: arms down, inside the box
    pose += rng.normal(scale=0.05, size=63)
    return {"betas": rng.normal(scale=0.3, size=(1, 10)), "global_orient": rng.normal(scale=0.05, size=(1, 3)),
            "body_pose": pose[None], "transl": np.array([[0.02 * k, 0.9, -0.01]]), "scale": np.array([1.0 + 0.05 * k]),
            "translation": np.array([0.0, 0.05, 0.0])}


def make_fake_thuman(root: Path) -> dict[str, Path]:
    """The fake release under ``root``; returns its folders and files."""
    from refu.body.smpl_backend import SMPLBody
    from refu.body.smpl_params import smpl_file_from_mapping

    models = root / "models"
    (models / "smplx").mkdir(parents=True)
    np.savez_compressed(models / "smplx" / "SMPLX_NEUTRAL.npz", **_box_man("smplx"))
    body = SMPLBody("smplx", model_dir=models)
    scans, fits = root / "THuman2.0_Release", root / "THuman2.0_smplx"
    texture = np.zeros((16, 16, 3), np.uint8)
    texture[:, :8], texture[:, 8:] = (40, 60, 200), (200, 180, 40)  # BGR
    for k, sid in enumerate(IDS):
        fit = _fit(k)
        (fits / sid).mkdir(parents=True)
        (fits / sid / "smplx_param.pkl").write_bytes(pickle.dumps(fit))
        raw = smpl_file_from_mapping({n: v for n, v in fit.items() if n not in ("scale", "translation")})
        posed = body.pose(raw.to_params(body).with_normalisation(None))
        used = np.unique(posed.faces)
        vertices = posed.vertices[used] * fit["scale"][0] + fit["translation"]
        faces = np.searchsorted(used, posed.faces) + 1
        uv = (vertices[:, :2] - vertices[:, :2].min(0)) / np.ptp(vertices[:, :2], axis=0)
        lines = ["mtllib material0.mtl", "usemtl material0"] + [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in vertices]
        lines += [f"vt {u:.5f} {v:.5f}" for u, v in uv] + ["f " + " ".join(f"{i}/{i}" for i in f) for f in faces]
        (scans / sid).mkdir(parents=True)
        (scans / sid / f"{sid}.obj").write_text("\n".join(lines) + "\n")
        (scans / sid / "material0.mtl").write_text("newmtl material0\nKd 1 1 1\nmap_Kd material0.jpeg\n")
        cv2.imwrite(str(scans / sid / "material0.jpeg"), texture)
    split = root / "split.json"
    split.write_text(json.dumps({"train": list(IDS[:2]), "test": [IDS[2]]}))
    return {"scans": scans, "fits": fits, "models": models, "split": split}


@pytest.fixture(scope="module")
def thuman(tmp_path_factory):
    return make_fake_thuman(tmp_path_factory.mktemp("thuman"))


def test_split_files_json_index_and_txt_folders(tmp_path):
    (tmp_path / "a.json").write_text(json.dumps({"splits": {"train": ["1", 2], "test": ["3"]}}))
    assert read_split_file(tmp_path / "a.json") == {"train": ("1", "2"), "test": ("3",)}
    (tmp_path / "lists").mkdir()
    (tmp_path / "lists" / "train.txt").write_text("0001\n0002\n\n# note\n")
    (tmp_path / "lists" / "test.txt").write_text("0003\n")
    assert read_split_file(tmp_path / "lists") == {"test": ("0003",), "train": ("0001", "0002")}
    (tmp_path / "bad.json").write_text(json.dumps({"train": ["1"], "test": ["1"]}))
    with pytest.raises(ValueError, match="'1' is in splits 'train' and 'test'"):
        read_split_file(tmp_path / "bad.json")
    splits = write_split_file(tmp_path / "s.json", [f"{i:04d}" for i in range(10)], test=3, seed=1)
    assert len(splits["test"]) == 3 and set(splits["train"]).isdisjoint(splits["test"])
    assert read_split_file(tmp_path / "s.json") == splits


def test_a_thuman_folder_gets_splits_from_a_list_file_or_an_index(thuman, tmp_path):
    with pytest.raises(ValueError, match="split file"):
        RefuDataset(thuman["scans"], split="train", config=SampleConfig.test())
    options = ScanOptions(split_file=thuman["split"], smpl_dir=thuman["models"])
    dataset = RefuDataset(thuman["scans"], split="train", config=SampleConfig.test(), scans=options)
    assert [s.id for s in dataset.subjects] == list(IDS[:2]) and dataset.conditioning == "smplx (neutral)"
    sample = dataset[0]
    assert sample.body_volume.sum() > 50 and sample.mask.sum() > 50
    # The fake scans are their fits' surfaces: posed with the SMPL-X model, the fit lands on the scan.
    from scipy.spatial import cKDTree

    entry = dataset._subject(1)
    body_vertices, _ = dataset._posed_body(entry)
    assert cKDTree(body_vertices).query(entry.scan.mesh.vertices)[0].max() < 1e-4
    (thuman["scans"] / "index.json").write_text(thuman["split"].read_text().replace("{", '{"splits": {', 1) + "}")
    try:
        listing = list_scan_folder(thuman["scans"])
        assert listing.layout == "thuman2" and listing.splits["test"] == (IDS[2],)
        assert len(RefuDataset(thuman["scans"], split="test", config=SampleConfig.test(),
                               scans=ScanOptions(smpl_dir=thuman["models"]))) == 1
    finally:
        (thuman["scans"] / "index.json").unlink()


def test_loader_workers_give_the_samples_the_main_process_gives(thuman):
    import torch

    from refu.training.loader import cache_subjects, make_loader, subject_bytes

    options = ScanOptions(split_file=thuman["split"], smpl_dir=thuman["models"])
    dataset = RefuDataset(thuman["scans"], split="train", config=SampleConfig.test(), scans=options,
                          views_per_subject=4)
    assert 10_000 < subject_bytes(dataset) < 10_000_000
    assert cache_subjects(dataset, workers=2) == 2  # both fit in memory
    batches = [[0, 5], [6, 1]]
    here = list(make_loader(dataset, batches, workers=0, device="cpu"))
    there = list(make_loader(dataset, batches, workers=2, device="cpu"))  # the SMPL-X factory travels along
    for a, b in zip(here, there):
        assert a.subject_id == b.subject_id and torch.equal(a.image, b.image) and torch.equal(a.occ_alpha, b.occ_alpha)


def test_refu_data_lists_the_folder_and_writes_a_split(thuman, tmp_path, capsys):
    from refu.scripts.data import main

    assert main(["list", "--data", str(thuman["scans"]), "--splits", str(thuman["split"]), "--smpl-dir",
                 str(thuman["models"])]) == 0
    out = capsys.readouterr().out
    assert "thuman2 layout" in out and "3 subjects, 3 with body fits; bodies posed by: smplx (neutral)" in out
    assert "split test: 1 listed, 1 found here" in out
    assert main(["split", "--data", str(thuman["scans"]), "--out", str(tmp_path / "s.json"), "--test", "1"]) == 0
    assert len(read_split_file(tmp_path / "s.json")["train"]) == 2
    assert main(["split", "--data", str(thuman["scans"]), "--out", str(tmp_path / "s.json")]) == 2


def test_prerendered_views_are_the_live_renders(thuman, tmp_path, capsys):
    import torch

    from refu.configs import preset
    from refu.scripts.data import main

    args = ["prerender", "--data", str(thuman["scans"]), "--view-cache", str(tmp_path / "views"), "--preset", "test"]
    assert main(args) == 0 and "1080 views rendered" in capsys.readouterr().out
    assert main(args) == 0 and "0 views rendered, 1080 were there" in capsys.readouterr().out
    from refu.data.dataset import sample_config
    from refu.training.recipes import recipe

    config = sample_config(preset("test"), "fusion", recipe("test").fusion)
    options = ScanOptions(split_file=thuman["split"], smpl_dir=thuman["models"])
    live = RefuDataset(thuman["scans"], split="train", config=config, scans=options)
    cached = RefuDataset(thuman["scans"], split="train", config=config,
                         scans=ScanOptions(split_file=thuman["split"], smpl_dir=thuman["models"],
                                           view_cache=tmp_path / "views"))
    assert cached.views.load(IDS[0], 17.0) is not None and cached.views.load(IDS[0], 17.5) is None
    a, b = live[1], cached[1]
    for name in ("image", "back_image"):
        assert (getattr(a, name) - getattr(b, name)).abs().max() <= 0.5 / 255 + 1e-6
    for name in ("mask", "back_mask", "occ_points", "occ_alpha", "ray_rgb", "body_volume"):
        assert torch.equal(getattr(a, name), getattr(b, name))


def test_train_every_stage_and_evaluate_on_the_thuman_folder(thuman, tmp_path, capsys):
    from refu.checkpoint import load_checkpoint
    from refu.scripts.eval import main as evaluate
    from refu.scripts.train import main as train

    common = ["--data", str(thuman["scans"]), "--splits", str(thuman["split"]), "--smpl-dir", str(thuman["models"]),
              "--preset", "test", "--checkpoint-every", "1", "--log-every", "1", "--preview-every", "0"]
    runs = tmp_path / "runs"
    assert train(["initial", "--out", str(runs / "i"), "--steps", "1", "--workers", "0"] + common) == 0
    assert train(["refine", "--out", str(runs / "r"), "--steps", "1", "--views-per-subject", "1", "--from",
                  str(runs / "i" / "initial.safetensors")] + common) == 0
    assert train(["fusion", "--out", str(runs / "f"), "--steps", "1", "--workers", "0", "--amp", "bf16", "--tf32",
                  "--from", str(runs / "r" / "refine.safetensors")] + common) == 0
    assert "--amp bf16 ignored: mixed precision and TF32 are for CUDA devices" in capsys.readouterr().out
    ckpt = load_checkpoint(runs / "f" / "fusion.safetensors")
    assert {s: ckpt.stages[s].info["body_model"] for s in ("initial", "refine", "fusion")} == dict.fromkeys(
        ("initial", "refine", "fusion"), "smplx (neutral)")
    assert ckpt.stages["fusion"].info["precision"] == "float32"
    out = tmp_path / "eval"
    assert evaluate(["--ckpt", str(runs / "f" / "fusion.safetensors"), "--data", str(thuman["scans"]), "--splits",
                     str(thuman["split"]), "--smpl-dir", str(thuman["models"]), "--views", "1", "--resolution",
                     "32", "--out", str(out)]) == 0
    summary = (out / "summary.md").read_text()
    assert "1 subjects x 1 views" in summary and "| fused |" in summary


def test_eval_refuses_bodies_of_another_model_than_the_checkpoints(thuman, tmp_path, capsys):
    import dataclasses

    from refu.checkpoint import StageState, save_checkpoint
    from refu.configs import preset
    from refu.fields import ImplicitField
    from refu.scripts.eval import main as evaluate

    p = preset("test")
    net = ImplicitField(p.field_config("initial"))  # untrained, recorded before body models were: Anny
    meta = {"preset": p.name, "preset_config": dataclasses.asdict(p)}
    anny = save_checkpoint(tmp_path / "anny.safetensors", meta=meta,
                           stages={"initial": StageState.from_module(net, config=net.config, info={"steps": 0})})
    assert evaluate(["--ckpt", str(anny), "--data", str(thuman["scans"]), "--splits",
                     str(thuman["split"]), "--smpl-dir", str(thuman["models"]), "--out", str(tmp_path)]) == 2
    assert "trained on anny bodies, but this evaluation poses smplx (neutral)" in capsys.readouterr().err
