"""refu-eval end to end on a test-preset checkpoint (2 views, 32^3 grids): rows, shards, merge, summary."""

import csv

import pytest

from refu.evaluation.protocol import COLUMNS, EvalConfig, merge_results, parse_shard, run_protocol, summarise

CONFIG = EvalConfig(views=2, resolution=32, n_samples=500, sheet_rows=2)


def test_protocol_writes_rows_per_stage_and_shards_merge_to_the_same_table(trained_test_checkpoints, tmp_path):
    ckpt, data = trained_test_checkpoints["full"], trained_test_checkpoints["data"]
    whole = run_protocol(ckpt, data, tmp_path / "whole", CONFIG, progress=False)
    rows = list(csv.DictReader(open(whole)))
    assert rows and set(rows[0]) == set(COLUMNS)
    assert {r["yaw"] for r in rows} == {"0", "180"}
    assert {r["stage"] for r in rows} <= {"initial", "refined", "fused"} and "initial" in {r["stage"] for r in rows}
    for r in rows:
        assert float(r["psnr"]) > 0 and -1 <= float(r["ssim"]) <= 1 and r["lpips"] == "" and r["reid"] == ""
    refined = [r for r in rows if r["stage"] == "refined"]
    initial = {r["yaw"]: r for r in rows if r["stage"] == "initial"}
    for r in refined:  # the refined mesh has the initial geometry
        assert r["p2s_cm"] == initial[r["yaw"]]["p2s_cm"]
    assert (tmp_path / "whole" / "sheet_shard0of1.png").is_file()
    summary = merge_results(tmp_path / "whole").read_text()
    assert "| initial |" in summary and "not computed" in summary
    assert f"checkpoint `{ckpt.resolve()}`" in summary and "gt bodies, 32^3 grids" in summary
    assert "back view mirror-averaged" in summary
    split = tmp_path / "split"
    for i in range(2):
        run_protocol(ckpt, data, split, CONFIG, shard=(i, 2), progress=False)
    merge_results(split)
    a = sorted((r["subject"], r["yaw"], r["stage"], r["p2s_cm"], r["psnr"]) for r in csv.DictReader(open(whole)))
    b = sorted((r["subject"], r["yaw"], r["stage"], r["p2s_cm"], r["psnr"])
               for r in csv.DictReader(open(split / "results.csv")))
    assert a == b


def test_shard_parsing_and_cli_errors(tmp_path, capsys):
    from refu.scripts.eval import main

    assert parse_shard("1/4") == (1, 4)
    for bad in ("4/4", "x", "1/0"):
        with pytest.raises(ValueError, match="shard"):
            parse_shard(bad)
    assert main(["--merge", str(tmp_path)]) == 2 and "no results" in capsys.readouterr().err
    assert main(["--data", str(tmp_path)]) == 2 and "--ckpt" in capsys.readouterr().err


def test_summary_reports_not_computed_and_means():
    rows = [{"subject": "s", "yaw": 0.0, "stage": "initial", "p2s_cm": 1.0, "chamfer_cm": 2.0, "gt_to_pred_cm": 3.0,
             "nc": 0.5, "psnr": 20.0, "ssim": 0.9, "lpips": None, "reid": None, "seconds": 1.0},
            {"subject": "s", "yaw": 90.0, "stage": "initial", "p2s_cm": 3.0, "chamfer_cm": 2.0, "gt_to_pred_cm": 3.0,
             "nc": 0.5, "psnr": 22.0, "ssim": 0.8, "lpips": None, "reid": None, "seconds": 1.0}]
    text = summarise(rows)
    assert "| initial | 2.000 | 2.000 | 0.500 |" in text and "| initial | 21.000 | 0.8500 | not computed |" in text


def test_merge_refuses_shards_of_different_settings_and_says_what_old_shards_lack(tmp_path):
    """Each shard records its settings beside its CSV; merging shards run with different ones (here the
    back view's pass) is refused, naming the setting; shards without a record merge with a note saying so."""
    import json

    from refu.evaluation.protocol import settings_line

    row = {"subject": "s", "yaw": 0.0, "stage": "initial", "p2s_cm": 1.0, "chamfer_cm": 2.0, "gt_to_pred_cm": 3.0,
           "nc": 0.5, "psnr": 20.0, "ssim": 0.9, "lpips": "", "reid": "", "seconds": 1.0}
    for i in range(2):
        with open(tmp_path / f"results_shard{i}of2.csv", "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=COLUMNS)
            writer.writeheader()
            writer.writerow({k: row.get(k, "") for k in COLUMNS})
    assert "not recorded" in merge_results(tmp_path).read_text()
    settings = {"checkpoint": "/c.safetensors", "data": "/d", "split": "test", "body": "estimated",
                "resolution": 256, "threshold": 0.5, "mirror_average": True}
    (tmp_path / "settings_shard0of2.json").write_text(json.dumps(settings))
    (tmp_path / "settings_shard1of2.json").write_text(json.dumps({**settings, "mirror_average": False}))
    with pytest.raises(ValueError, match=r"different settings \(mirror_average\)"):
        merge_results(tmp_path)
    (tmp_path / "settings_shard1of2.json").write_text(json.dumps(settings))
    text = merge_results(tmp_path).read_text()
    assert settings_line(settings) in text and "estimated bodies" in text and "back view mirror-averaged" in text
    assert "single pass" in settings_line({**settings, "mirror_average": False})
