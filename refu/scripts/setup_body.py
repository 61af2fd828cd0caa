"""``refu-setup``: prepare what refu needs once on a new machine (the Anny body model's cache)."""

from __future__ import annotations

import argparse
import sys
import time


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="refu-setup",
        description="Build the Anny body model's cache once (1-3 minutes and 1.5 GB of RAM the first time, "
                    "then a ~51 MB file that loads in well under a second). Everything else calls this "
                    "implicitly; running it first just makes the wait visible and separate. The cache lives "
                    "in $REFU_ANNY_CACHE, else $ANNY_CACHE_DIR, else ~/.cache/refu/anny.")
    p.parse_args(argv)
    from refu.body.anny_backend import AnnyBody, anny_cache_dir

    start = time.perf_counter()
    body = AnnyBody(verbose=True)
    files = sorted(anny_cache_dir().glob("v*/*.safetensors"))
    size = sum(f.stat().st_size for f in files) / 2**20
    print(f"Anny body model ready ({len(body.faces)} faces) in {time.perf_counter() - start:.1f} s; "
          f"cache {anny_cache_dir()} holds {size:.0f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
