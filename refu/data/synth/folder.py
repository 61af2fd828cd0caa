"""Write synthetic subjects to a data folder in refu's layout, in parallel, resumably.

Layout (read back by `refu.data.scans`):

    DIR/index.json                  {"format": "refu.synth/1", "seed", "accessory_rate", "subjects": [...],
                                     "splits": {...}, "synth_version"; "accessory_kinds" where not the
                                     default backpack}
    DIR/contact_sheet.png           front/back renders of every subject
    DIR/<id>/mesh.ply               watertight, vertex colours, normalised into the world box
    DIR/<id>/body.json              exact body parameters (refu.body/1) with the same normalisation
    DIR/<id>/meta.json              seed, garments, heights in cm, cm_per_unit, pose name...

Subject ``i`` of a run with seed ``S`` is built from its own seed (derived from (S, i)), so any subject
can be rebuilt alone and a run can be extended or resumed: finished subjects (those with all three
files) are kept and never rewritten. Each subject is written into a temporary folder that is renamed
into place when complete, so an interrupted run leaves no half-written subject.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from refu.data.synth.accessories import DEFAULT_KINDS, check_kinds

INDEX_FORMAT = "refu.synth/1"
SUBJECT_FILES = ("mesh.ply", "body.json", "meta.json")


def subject_seed(run_seed: int, index: int) -> int:
    """The seed subject ``index`` of a run with ``run_seed`` is built from."""
    return int(np.random.SeedSequence([int(run_seed), int(index)]).generate_state(1)[0])


def subject_id(index: int) -> str:
    return f"subject_{index:05d}"


def split_of(index: int, run_seed: int, test_fraction: float) -> str:
    """Train/test split by subject, fixed per subject (adding subjects never moves old ones)."""
    u = np.random.default_rng(subject_seed(run_seed, index) ^ 0x5EED).random()
    return "test" if u < test_fraction else "train"


@dataclass(frozen=True)
class SynthResult:
    out: Path
    built: list[str]
    kept: list[str]
    failed: dict[str, str]
    """Subject id -> error, for subjects that could not be built (the others are still written)."""
    seconds_per_subject: float


def is_complete(folder: Path) -> bool:
    return all((folder / name).is_file() for name in SUBJECT_FILES)


def check_output_folder(out: Path) -> None:
    """Refuse to write into a non-empty folder that is not a refu-synth folder (nothing is overwritten)."""
    if not out.exists():
        return
    if not out.is_dir():
        raise FileExistsError(f"{out} exists and is not a folder; choose another --out")
    entries = [p for p in out.iterdir() if not p.name.startswith(".")]
    if entries and not (out / "index.json").is_file():
        raise FileExistsError(f"{out} is not empty and holds no refu-synth index.json; choose an empty or new --out "
                              "(refu-synth never writes over files it did not make)")
    if (out / "index.json").is_file():
        try:
            fmt = json.loads((out / "index.json").read_text()).get("format")
        except json.JSONDecodeError as err:
            raise FileExistsError(f"{out}/index.json is not valid JSON ({err}); choose another --out") from err
        if fmt != INDEX_FORMAT:
            raise FileExistsError(f"{out}/index.json is not a refu-synth index (format {fmt!r})")


def _worker_init() -> None:
    import torch

    torch.set_num_threads(1)
    global _MODEL
    from refu.body.anny_backend import AnnyBody

    _MODEL = AnnyBody(verbose=False)


_MODEL = None  # one body model per worker process, set by _worker_init (never in the parent)


def _build_and_write(out: str, index: int, seed: int, voxel_size: float,
                     accessory_rate: float = 0.0, accessory_kinds: tuple[str, ...] = DEFAULT_KINDS,
                     synth_version: int | None = None) -> tuple[str, float]:
    import time

    from refu.data.synth.build import build_subject

    start = time.perf_counter()
    sid = subject_id(index)
    subject = build_subject(_MODEL, seed, subject_id=sid, voxel_size=voxel_size, accessory_rate=accessory_rate,
                            accessory_kinds=accessory_kinds,
                            **({} if synth_version is None else {"synth_version": synth_version}))
    final = Path(out) / sid
    tmp = Path(out) / f".{sid}.partial-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    subject.mesh.save_ply(tmp / "mesh.ply")
    subject.body.save(tmp / "body.json")
    (tmp / "meta.json").write_text(json.dumps({**subject.meta, "index": index}, indent=1))
    if final.exists():  # an incomplete folder from an older, interrupted run of ours
        shutil.rmtree(final)
    tmp.rename(final)
    return sid, time.perf_counter() - start


def synthesise(out: str | Path, *, subjects: int, seed: int, workers: int = 2, voxel_size: float = 0.006,
               test_fraction: float = 0.1, progress: Callable[[int, int], None] | None = None,
               accessory_rate: float = 0.0, accessory_kinds=DEFAULT_KINDS, synth_version: int | None = None
               ) -> SynthResult:
    """Make (or complete) a folder of ``subjects`` synthetic subjects from ``seed``; ``accessory_rate`` is
    each subject's chance of each opt-in accessory of ``accessory_kinds`` (`refu.data.synth.accessories`; 0
    draws none). ``synth_version`` (`refu.data.synth.build`): None, the current one for a new folder and the
    folder's own for one being extended (1 for folders from before versions were recorded); a folder is
    extended only with the rate, kinds and version it was made with."""
    from refu.data.synth.build import SYNTH_VERSION, SYNTH_VERSIONS

    accessory_kinds = check_kinds(accessory_kinds)
    if synth_version is not None and synth_version not in SYNTH_VERSIONS:
        raise ValueError(f"--synth-version must be one of {', '.join(map(str, SYNTH_VERSIONS))}, got {synth_version}")
    if subjects < 1:
        raise ValueError("--subjects must be at least 1")
    if not 0.0 <= accessory_rate <= 1.0:
        raise ValueError(f"--accessories must be a rate in [0, 1], got {accessory_rate}")
    out = Path(out)
    check_output_folder(out)
    out.mkdir(parents=True, exist_ok=True)
    if (out / "index.json").is_file():
        old = json.loads((out / "index.json").read_text())
        if int(old.get("seed", seed)) != seed:
            raise FileExistsError(f"{out} was made with --seed {old['seed']}; use that seed to extend it, "
                                  "or another --out")
        if float(old.get("accessory_rate", 0.0)) != accessory_rate:  # folders from before the option have none
            raise FileExistsError(f"{out} was made with --accessories {float(old.get('accessory_rate', 0.0)):g}; "
                                  "use that rate to extend it, or another --out")
        made_version = int(old.get("synth_version", 1))  # folders from before versions were recorded: 1
        if synth_version is not None and synth_version != made_version:
            raise FileExistsError(f"{out} was made with --synth-version {made_version}; use that version to "
                                  "extend it, or another --out")
        synth_version = made_version
        made = tuple(old.get("accessory_kinds", DEFAULT_KINDS))  # folders from before hoods have none
        if accessory_rate > 0 and made != accessory_kinds:
            raise FileExistsError(f"{out} was made with --accessory-kinds {','.join(made)}; use those kinds to "
                                  "extend it, or another --out")
    synth_version = SYNTH_VERSION if synth_version is None else synth_version
    if accessory_rate > 0 and "hood" in accessory_kinds and synth_version < 2:
        raise ValueError(f"{out} is made with --synth-version 1, which has no hoods; use version 2 (another --out)")
    todo = [i for i in range(subjects) if not is_complete(out / subject_id(i))]
    kept = [subject_id(i) for i in range(subjects) if i not in todo]
    built: list[str] = []
    failed: dict[str, str] = {}
    times: list[float] = []
    if todo:
        import multiprocessing as mp

        with ProcessPoolExecutor(max_workers=max(1, min(workers, len(todo))), mp_context=mp.get_context("spawn"),
                                 initializer=_worker_init) as pool:
            futures = {pool.submit(_build_and_write, str(out), i, subject_seed(seed, i), voxel_size, accessory_rate,
                                   accessory_kinds, synth_version): i for i in todo}
            for n, fut in enumerate(as_completed(futures), 1):
                try:
                    sid, dt = fut.result()
                except Exception as err:  # one bad subject must not cost the others
                    failed[subject_id(futures[fut])] = f"{type(err).__name__}: {err}"
                else:
                    built.append(sid)
                    times.append(dt)
                if progress:
                    progress(n, len(todo))
    ids = [subject_id(i) for i in range(subjects) if subject_id(i) not in failed]
    existing = json.loads((out / "index.json").read_text())["subjects"] if (out / "index.json").is_file() else []
    ids = sorted(set(ids) | set(existing))
    splits: dict[str, list[str]] = {"train": [], "test": []}
    for sid in ids:
        splits[split_of(int(sid.split("_")[1]), seed, test_fraction)].append(sid)
    index = {"format": INDEX_FORMAT, "seed": seed, "test_fraction": test_fraction, "voxel_size_m": voxel_size,
             "accessory_rate": accessory_rate, "synth_version": synth_version, "subjects": ids, "splits": splits}
    if accessory_kinds != DEFAULT_KINDS:  # absent for the default: folders stay as they were written
        index["accessory_kinds"] = list(accessory_kinds)
    tmp = out / ".index.json.tmp"
    tmp.write_text(json.dumps(index, indent=1))
    tmp.replace(out / "index.json")
    return SynthResult(out, sorted(built), kept, failed, float(np.mean(times)) if times else 0.0)


def write_contact_sheet(out: str | Path, ids: list[str], *, size: int = 256, columns: int = 4) -> Path:
    """Render every listed subject front and back into ``out/contact_sheet.png``."""
    from refu.data.contact_sheet import contact_sheet, save_rgb, subject_tile
    from refu.data.mesh import load_ply

    out = Path(out)
    tiles = []
    for sid in ids:
        meta = json.loads((out / sid / "meta.json").read_text())
        label = f"{sid}  {meta.get('pose', '')}  " + " ".join(g for g in meta.get("garments", []) if ":" not in g)
        tiles.append(subject_tile(load_ply(out / sid / "mesh.ply"), label, size=size))
    path = out / "contact_sheet.png"
    save_rgb(path, contact_sheet(tiles, columns=columns))
    return path
