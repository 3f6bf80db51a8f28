"""Run folders on disk, light (standard library only): whether one can be made (`unwritable`), the
lock that keeps one run per folder, the hidden folder a run is written into and its publication
whole, and files opened without following a planted symbolic link."""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import shutil
import tempfile
from pathlib import Path


def unwritable(out_dir: Path) -> str | None:
    """Why a run folder (or an output file) at out_dir could not be written, or None: checked before a
    run starts, so a bad --out costs nothing. The message names the path asked for, and the folder
    (itself, or its nearest existing parent) that keeps it from being made."""
    asked = Path(out_dir).expanduser().absolute()
    ancestor = asked.parent
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        return f"{asked}: {ancestor} is a file, so nothing can be made under it"
    try:
        tempfile.TemporaryFile(dir=ancestor).close()  # a probe: read-only mounts, quotas and ACLs answer too
        os.rmdir(tempfile.mkdtemp(dir=ancestor))  # and folders (what a run folder needs)
    except OSError as exc:
        where = "its folder" if ancestor == asked.parent else f"its nearest existing folder, {ancestor},"
        return f"{asked}: cannot be made: {where} takes no new files or folders ({exc.strerror})"
    return None


class RunFolderBusy(RuntimeError):
    """Another run is writing to the same --out."""


@contextlib.contextmanager
def run_folder_lock(out_dir: Path):
    """Hold the lock of a run folder (a sibling .lock file) for the whole run: a second run on the same
    --out is refused instead of mixing its files with the first one's. The lock file goes when the run
    ends (removed while still held; a process that locked the removed file sees it is gone and locks
    the new one), so finished runs leave no empty .NAME.lock behind."""
    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    path = out_dir.parent / f".{out_dir.name}.lock"
    while True:
        handle = os.fdopen(open_no_follow(path, os.O_RDWR | os.O_CREAT), "r+")
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            holder = handle.read().strip() or "?"
            handle.close()
            raise RunFolderBusy(f"{out_dir} is in use by another run (pid {holder})") from None
        try:
            current = os.stat(path, follow_symlinks=False).st_ino
        except FileNotFoundError:
            current = None
        if current == os.fstat(handle.fileno()).st_ino:
            break
        handle.close()  # the run that held it has ended and removed it: lock the file now in its place
    with handle:
        handle.seek(0)
        handle.truncate()
        handle.write(str(os.getpid()))
        handle.flush()
        try:
            yield
        finally:
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
            fcntl.flock(handle, fcntl.LOCK_UN)


def publish_folder(partial: Path, out_dir: Path) -> None:
    """Move a completely written folder into place, replacing an older run there: at no time does
    `out_dir` hold a half-written run."""
    old = out_dir.parent / f".{out_dir.name}.old-{os.getpid()}"
    if out_dir.exists():
        out_dir.rename(old)
    partial.rename(out_dir)
    shutil.rmtree(old, ignore_errors=True)


def partial_folder(out_dir: Path) -> Path:
    """A fresh hidden sibling of `out_dir` to write a run into; the leftovers of killed runs (the
    caller holds the folder's lock, so no other writer is alive) are removed."""
    for leftover in out_dir.parent.glob(f".{out_dir.name}.partial-*"):
        shutil.rmtree(leftover, ignore_errors=True)
    return Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.partial-", dir=out_dir.parent))  # new, private, unguessable


def open_no_follow(path: Path, flags: int, mode: int = 0o644) -> int:
    """os.open that refuses a symbolic link in the file's place (one planted to make this process
    overwrite another file): OSError ELOOP naming the file."""
    try:
        return os.open(path, flags | os.O_NOFOLLOW | os.O_CLOEXEC, mode)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise OSError(errno.ELOOP, "it is a symbolic link, refused (remove it: it could point at any file)",
                          str(path)) from None
        raise
