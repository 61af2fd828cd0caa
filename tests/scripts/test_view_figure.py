"""scripts/make_view_figure.py: sheets side by side, the later ones without their source column, rows kept,
errors in one line, nothing overwritten."""

import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "scripts"))  # the scripts are not a package
import make_view_figure as fig  # noqa: E402


def _sheet(value: int, rows: int = 3, cell: int = 8) -> np.ndarray:
    """A 4-column sheet whose cell (r, c) holds value + 10 * c + r."""
    out = np.zeros((rows * cell, 4 * cell, 3), np.uint8)
    for r in range(rows):
        for c in range(4):
            out[r * cell:(r + 1) * cell, c * cell:(c + 1) * cell] = value + 10 * c + r
    return out


def test_later_sheets_lose_their_source_column_and_rows_are_kept_from_the_top():
    out = fig.compose([_sheet(0), _sheet(100)], rows=2)
    assert out.shape == (16, 7 * 8, 3)
    cells = out[::8, ::8, 0]
    assert cells[0].tolist() == [0, 10, 20, 30, 110, 120, 130]  # source, left's 3, right's 3
    assert cells[1].tolist() == [1, 11, 21, 31, 111, 121, 131]


def test_mismatched_sheets_are_refused():
    with pytest.raises(ValueError, match="equal"):
        fig.compose([_sheet(0), _sheet(0, rows=2)])
    with pytest.raises(ValueError, match="at least one"):
        fig.compose([])


def test_the_script_writes_a_jpeg_and_never_overwrites(tmp_path, capsys):
    a, b = tmp_path / "a.png", tmp_path / "b.png"
    Image.fromarray(_sheet(0)).save(a)
    Image.fromarray(_sheet(100)).save(b)
    out = tmp_path / "fig.jpg"
    assert fig.main([str(a), str(b), "--out", str(out), "--cell", "16"]) == 0
    assert Image.open(out).size == (7 * 16, 3 * 16)
    assert fig.main([str(a), "--out", str(out)]) == 2
    assert "exists" in capsys.readouterr().err
    (tmp_path / "bad.png").write_bytes(b"not a png")
    assert fig.main([str(tmp_path / "bad.png"), "--out", str(tmp_path / "x.jpg")]) == 2
