import json

import cv2
import pytest

from refu.data.scans import load_scan, read_scan_folder
from refu.data.synth.folder import SUBJECT_FILES, split_of, subject_seed, synthesise
from refu.scripts.synth import main


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "data"
    assert main(["--out", str(out), "--subjects", "2", "--seed", "5", "--workers", "1", "--voxel-size", "0.012"]) == 0
    return out


def test_cli_writes_the_refu_layout_and_a_contact_sheet(folder):
    index = json.loads((folder / "index.json").read_text())
    assert index["subjects"] == ["subject_00000", "subject_00001"]
    assert sorted(index["splits"]["train"] + index["splits"]["test"]) == index["subjects"]
    for sid in index["subjects"]:
        assert all((folder / sid / f).is_file() for f in SUBJECT_FILES)
        meta = json.loads((folder / sid / "meta.json").read_text())
        assert meta["seed"] == subject_seed(5, int(sid.split("_")[1]))
        assert meta["garments"] and meta["height_cm"] > 100
    sheet = cv2.imread(str(folder / "contact_sheet.png"))
    assert sheet is not None and sheet.shape[1] == 2 * 2 * 256


def test_the_scan_reader_reads_it_back(folder):
    infos = read_scan_folder(folder)
    assert [i.id for i in infos] == ["subject_00000", "subject_00001"]
    s = load_scan(infos[0])
    assert s.body is not None and s.body["backend"] == "anny"
    assert abs(s.mesh.vertices).max() < 1.0 and s.cm_per_unit > 50


def test_rerun_keeps_finished_subjects_and_extends(folder):
    before = (folder / "subject_00000" / "mesh.ply").stat().st_mtime_ns
    r = synthesise(folder, subjects=2, seed=5, workers=1, voxel_size=0.012)
    assert r.built == [] and r.kept == ["subject_00000", "subject_00001"]
    assert (folder / "subject_00000" / "mesh.ply").stat().st_mtime_ns == before


def test_refuses_foreign_folders_and_other_seeds(folder, tmp_path, capsys):
    (tmp_path / "mine.txt").write_text("precious")
    assert main(["--out", str(tmp_path), "--subjects", "1"]) == 2
    assert "never writes over" in capsys.readouterr().err
    assert (tmp_path / "mine.txt").read_text() == "precious"
    with pytest.raises(FileExistsError, match="--seed 5"):
        synthesise(folder, subjects=3, seed=6, workers=1)
    assert main(["--out", str(tmp_path / "x"), "--subjects", "0"]) == 2


def test_splits_are_per_subject_and_stable():
    assert [split_of(i, 0, 0.25) for i in range(50)] == [split_of(i, 0, 0.25) for i in range(50)]
    assert 3 < sum(split_of(i, 0, 0.25) == "test" for i in range(50)) < 25
