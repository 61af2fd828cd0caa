"""Remake the pictures the README shows (committed under docs/), from the project's own commands.

    python scripts/make_docs_figures.py [--data data/synth] [--viewer]

docs/synth_contact_sheet.jpg: the contact sheet of `refu-synth --out DATA --subjects 8 --seed 0`.
With --viewer, also the viewer screenshots (headless Chromium, the bundled checkpoint and first sample,
256^3 meshes): docs/viewer_fused.png (fused mesh over the live c' view), docs/viewer_gamma.png (the mesh
coloured by its gammas over the live gamma view) and docs/viewer_warp.png (the warp panel open, the live
warp view and 3D warp segments).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default="data/synth", help="refu-synth folder to (re)use (default: data/synth)")
    p.add_argument("--viewer", action="store_true", help="also the viewer screenshots (needs assets/ and chromium)")
    p.add_argument("--only-viewer", action="store_true", help="only the viewer screenshots")
    args = p.parse_args()
    docs = Path(__file__).resolve().parents[1] / "docs"
    if args.viewer or args.only_viewer:
        from refu_viewer import snapshot

        common = ["--resolution", "256", "--size", "1280x800"]
        for name, extra in (("viewer_fused.png", ["--meshes", "fused", "--render", "c'", "--yaw", "35"]),
                            ("viewer_gamma.png", ["--meshes", "fused", "--colour", "gamma", "--render", "gamma",
                                                  "--yaw", "150"]),
                            ("viewer_warp.png", ["--meshes", "", "--render", "warp", "--warp-lines", "300",
                                                 "--toggle", "Warp,Meshes,Input", "--camera", "side",
                                                 "--size", "1280x1000"])):
            snapshot.main(common + extra + ["--out", str(docs / name)])
        if args.only_viewer:
            return
    from refu.data.synth.folder import synthesise, write_contact_sheet

    r = synthesise(args.data, subjects=8, seed=0, workers=2)
    sheet = write_contact_sheet(args.data, sorted(r.built + r.kept))
    out = docs / "synth_contact_sheet.jpg"
    cv2.imwrite(str(out), cv2.imread(str(sheet)), [cv2.IMWRITE_JPEG_QUALITY, 88])
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
