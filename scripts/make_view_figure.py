"""The README's back- and side-view figures from ``benchmarks/bench_back_view.py`` sheets.

    python benchmarks/bench_back_view.py --ckpt CKPT --data data/demo/test --views 1 --target left \\
        --sheet runs/left_sheet.png      # and the same with --target right
    python scripts/make_view_figure.py runs/left_sheet.png runs/right_sheet.png --out docs/side_views_four.jpg

Each sheet has one row per source view and four columns (source, coarse, refined, true view). The sheets are
put side by side, every sheet after the first without its source column (the same source images), so two
sheets give source | coarse, refined, true left | coarse, refined, true right. ``--rows`` keeps the first rows
(a ``--views 4`` sheet's first rows are its yaw-0 views); ``--cell`` is the output size of one cell (pixels).
Writes a JPEG (quality 90) and never overwrites an existing file without ``--overwrite``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from PIL import Image

COLUMNS = 4


def compose(sheets: list[np.ndarray], *, rows: int | None = None) -> np.ndarray:
    """``sheets`` (H, 4 * W, 3) uint8 of equal size -> (rows * W, (1 + 3 * len(sheets)) * W, 3): the first
    sheet whole, the others without their first column."""
    if not sheets:
        raise ValueError("give at least one sheet")
    shape = sheets[0].shape
    if any(s.shape != shape for s in sheets) or shape[1] % COLUMNS:
        raise ValueError(f"the sheets must be equal and {COLUMNS} columns wide, got {[s.shape for s in sheets]}")
    cell = shape[1] // COLUMNS
    if shape[0] % cell:
        raise ValueError(f"a sheet's height {shape[0]} is not a whole number of {cell}-pixel rows")
    keep = shape[0] if rows is None else min(shape[0], rows * cell)
    parts = [sheets[0][:keep]] + [s[:keep, cell:] for s in sheets[1:]]
    return np.concatenate(parts, axis=1)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("sheets", type=Path, nargs="+", help="bench_back_view.py sheets (PNG), in column order")
    p.add_argument("--out", type=Path, required=True, help="JPEG to write")
    p.add_argument("--rows", type=int, default=None, help="keep the first ROWS rows (default: all)")
    p.add_argument("--cell", type=int, default=128, help="output pixels per cell (default 128)")
    p.add_argument("--overwrite", action="store_true")
    args = p.parse_args(argv)
    if args.out.exists() and not args.overwrite:
        print(f"make_view_figure: {args.out} exists; pass --overwrite to replace it", file=sys.stderr)
        return 2
    try:
        sheets = [np.asarray(Image.open(path).convert("RGB")) for path in args.sheets]
        figure = compose(sheets, rows=args.rows)
    except (OSError, ValueError) as err:
        print(f"make_view_figure: {err}", file=sys.stderr)
        return 2
    cell = sheets[0].shape[1] // COLUMNS
    size = (figure.shape[1] * args.cell // cell, figure.shape[0] * args.cell // cell)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(figure).resize(size, Image.LANCZOS).save(args.out, quality=90)
    print(f"{args.out}: {size[0]}x{size[1]}, {len(sheets)} sheet(s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
