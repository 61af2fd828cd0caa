"""Remake the pictures the README shows (committed under docs/), from the project's own commands.

    python scripts/make_docs_figures.py [--data data/synth]

docs/synth_contact_sheet.jpg: the contact sheet of `refu-synth --out DATA --subjects 8 --seed 0`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default="data/synth", help="refu-synth folder to (re)use (default: data/synth)")
    args = p.parse_args()
    from refu.data.synth.folder import synthesise, write_contact_sheet

    r = synthesise(args.data, subjects=8, seed=0, workers=2)
    sheet = write_contact_sheet(args.data, sorted(r.built + r.kept))
    out = Path(__file__).resolve().parents[1] / "docs" / "synth_contact_sheet.jpg"
    cv2.imwrite(str(out), cv2.imread(str(sheet)), [cv2.IMWRITE_JPEG_QUALITY, 88])
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
