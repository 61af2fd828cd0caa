"""All-or-nothing output folders for the command-line tools.

:func:`stage_folder` checks an output folder before any work (not a file, not under a file, no files of
other origin inside, nothing replaced without ``overwrite``, the parent writable) and opens a temporary
sibling folder ``.<name>.<pid>.<hex>.refu-tmp``; the caller writes everything there, checking each write
(:func:`checked_imwrite`), then :func:`commit_folder` renames it into place, swapping out a previous
folder only once the new one is whole; :func:`discard_folder` removes it after a failure, so a failed run
leaves neither a partial folder nor a damaged previous one. Temporary siblings of dead processes (a
killed run) are removed the next time the same folder is staged. Failures are :class:`OutputError`, one
line that says what to do.
"""

from __future__ import annotations

import errno
import os
import secrets
import shutil
from collections.abc import Collection
from dataclasses import dataclass
from pathlib import Path

import numpy as np

_SUFFIX = ".refu-tmp"


class OutputError(Exception):
    """An output folder that cannot be used or written; the message is one line for the user."""


@dataclass(frozen=True)
class StagedFolder:
    """A temporary folder beside ``target`` that becomes ``target`` on :func:`commit_folder`."""

    target: Path
    """The folder the user asked for."""
    tmp: Path
    """Where the outputs are written until the commit."""
    created: tuple[Path, ...]
    """Parent folders made for it (innermost first), removed again if the run fails."""

    def final(self, path: str | os.PathLike | None) -> str:
        """Where ``path`` (inside :attr:`tmp`) ends up after the commit: the name a message should give."""
        if path is None:
            return str(self.target)
        p = Path(os.fsdecode(path))
        return str(self.target / p.relative_to(self.tmp)) if p.is_relative_to(self.tmp) else str(p)


def describe_os_error(err: OSError, what: str) -> str:
    """One line for a failed write of ``what``: the reason and what to do."""
    hint = {errno.ENOSPC: "the disk is full; free some space or choose another --out",
            errno.EDQUOT: "the disk quota is exhausted; free some space or choose another --out",
            errno.EROFS: "the file system is read-only; choose another --out",
            errno.EACCES: "permission denied; choose a folder you can write to",
            errno.EPERM: "permission denied; choose a folder you can write to"}.get(err.errno)
    return f"could not write {what}: {hint or err.strerror or err}"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # exists, owned by someone else
        return True
    return True


def _remove_stale(parent: Path, name: str) -> None:
    """Temporary siblings of ``name`` left by processes that no longer run (a killed run)."""
    for tmp in parent.glob(f".{name}.*{_SUFFIX}"):
        pid, _, rest = tmp.name[len(name) + 2:].partition(".")
        if not pid.isdigit() or int(pid) == os.getpid() or _pid_alive(int(pid)):
            continue
        if rest == f"old{_SUFFIX}" and not (parent / name).exists():
            tmp.rename(parent / name)  # killed mid-swap: the previous folder is the user's, put it back
        else:
            shutil.rmtree(tmp, ignore_errors=True)


def _check_target(target: Path, owned: Collection[str], overwrite: bool) -> None:
    for p in (target, *target.parents):
        if p.exists() and not p.is_dir():
            where = "is a file" if p == target else f"lies under {p}, which is a file"
            raise OutputError(f"--out {target} {where}; choose a folder")
        if p.exists():
            break
    if not target.is_dir():
        return
    entries = sorted(e.name for e in target.iterdir())
    foreign = [e for e in entries if e not in owned]
    if foreign:
        raise OutputError(f"--out {target} holds files this command did not write ({', '.join(foreign[:4])}"
                          f"{' ...' if len(foreign) > 4 else ''}); choose a new or empty folder")
    if entries and not overwrite:
        raise OutputError(f"{target} already holds {', '.join(entries[:4])}{' ...' if len(entries) > 4 else ''}; "
                          "pass --overwrite to replace them, or choose another --out")


def stage_folder(target: Path, *, owned: Collection[str], overwrite: bool) -> StagedFolder:
    """Check ``target`` and open its temporary sibling (see the module docstring). ``owned`` are the names
    the command may write: an existing ``target`` holding anything else is refused, one holding them only
    with ``overwrite``. Raises :class:`OutputError`."""
    target = Path(os.path.abspath(target))
    if target.is_symlink():  # the swap renames the folder itself: work on the one the link names
        target = target.resolve()
    _check_target(target, owned, overwrite)
    created = [p for p in target.parents if not p.exists()]
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        _remove_stale(target.parent, target.name)
        tmp = target.parent / f".{target.name}.{os.getpid()}.{secrets.token_hex(4)}{_SUFFIX}"
        tmp.mkdir()
        probe = tmp / ".probe"  # mkdir alone succeeds on some read-only mounts' caches
        probe.write_bytes(b"x")
        probe.unlink()
    except OSError as err:
        _remove_created(tuple(created))
        raise OutputError(describe_os_error(err, f"into {target.parent}")) from err
    return StagedFolder(target=target, tmp=tmp, created=tuple(created))


def _remove_created(created: tuple[Path, ...]) -> None:
    for p in created:  # innermost first
        try:
            p.rmdir()
        except OSError:
            break


def discard_folder(staged: StagedFolder) -> None:
    """Remove the temporary folder (and the parents made for it); the target is left as it was."""
    shutil.rmtree(staged.tmp, ignore_errors=True)
    _remove_created(staged.created)


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:  # not possible on every platform; the rename itself is still atomic
        pass
    finally:
        os.close(fd)


def commit_folder(staged: StagedFolder) -> None:
    """Rename the temporary folder onto the target. A previous target is moved aside first and deleted
    only after the new folder is in place; if the swap fails it is put back. Raises :class:`OutputError`."""
    for entry in staged.tmp.iterdir():
        if entry.is_file():
            with open(entry, "rb") as f:
                os.fsync(f.fileno())
    old = None
    try:
        if staged.target.exists():
            old = staged.target.with_name(f".{staged.target.name}.{os.getpid()}.old{_SUFFIX}")
            os.rename(staged.target, old)
        os.rename(staged.tmp, staged.target)
    except OSError as err:
        if old is not None and not staged.target.exists():
            os.rename(old, staged.target)
        discard_folder(staged)
        raise OutputError(describe_os_error(err, str(staged.target))) from err
    _fsync_dir(staged.target.parent)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def checked_imwrite(path: Path, image: np.ndarray) -> None:
    """Write ``image`` (OpenCV channel order) as the format of ``path``'s suffix. Encoded in memory and
    written by Python, so a failed write raises OSError (``cv2.imwrite`` only returns False, or nothing
    useful on a full disk)."""
    import cv2

    ok, encoded = cv2.imencode(Path(path).suffix, image)
    if not ok:
        raise OSError(errno.EIO, f"OpenCV could not encode {Path(path).name}", str(path))
    with open(path, "wb") as f:
        f.write(encoded.tobytes())


def checked_save_npy(path: Path, array: np.ndarray) -> None:
    """``np.save`` through a Python file write, so a full disk raises OSError with its errno (numpy's
    ``tofile`` path raises one without it)."""
    import io

    buffer = io.BytesIO()
    np.save(buffer, array)
    with open(path, "wb") as f:
        f.write(buffer.getbuffer())
