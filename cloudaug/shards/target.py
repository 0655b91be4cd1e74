"""Where a dataset may be written: what `--overwrite` may replace, and one writer at a time.

`check_target` refuses to replace anything but a cloudaug dataset, and never a path that
is, contains or lies inside one of the run's own inputs (drives, pose files, depth
folders, the work folder). `TargetLock` holds an exclusive `flock` on a hidden lock file
beside the target (or inside a work folder) for the whole run, so a second run to the
same output fails at once instead of silently replacing the first one's dataset.
"""
from __future__ import annotations

import errno
import fcntl
import os
import time
import warnings
from pathlib import Path

from cloudaug import CloudaugError, CloudaugWarning


def is_cloudaug_dataset(path: Path) -> bool:
    """True when `path` is stored in a registered format and its root says format=cloudaug."""
    from cloudaug.shards.formats import detect, get_format
    try:
        backend = get_format(detect(path)).open(path)
    except (CloudaugError, OSError, ValueError):
        return False
    try:
        return backend.attrs().get("format") == "cloudaug"
    except (CloudaugError, OSError, ValueError, KeyError):
        return False
    finally:
        backend.close()


def _related(a: Path, b: Path) -> str | None:
    """How path a relates to b: 'is', 'contains', 'lies inside', or None."""
    if a == b:
        return "is"
    if a in b.parents:
        return "contains"
    if b in a.parents:
        return "lies inside"
    return None


def check_target(target: Path, overwrite: bool, protected: dict[str, Path] | None = None) -> None:
    """Raise unless `target` may be written: it does not exist, or `overwrite` is given and
    it is a cloudaug dataset that is none of (and holds none of) the protected paths.
    `protected` maps a description ("input drive", "pose file", ...) to a path."""
    target = Path(target)
    exists = target.exists() or target.is_symlink()
    real = Path(os.path.realpath(target))
    for what, p in (protected or {}).items():
        rel = _related(real, Path(os.path.realpath(p)))
        if rel == "is" or (rel == "contains" and exists):
            raise CloudaugError(f"{target}: the output {rel} the {what} {p}; choose another --out")
    if not exists:
        if not target.parent.exists():
            raise CloudaugError(f"{target.parent}: output folder does not exist")
        return
    if not overwrite:
        raise CloudaugError(f"{target}: already exists (pass --overwrite to replace it)")
    if not is_cloudaug_dataset(target):
        kind = "folder" if target.is_dir() else "file"
        raise CloudaugError(f"{target}: is a {kind} that is not a cloudaug dataset; --overwrite replaces only "
                            "cloudaug datasets (remove it yourself if it is not needed)")


# Locks this process holds, by lock-file path, so nested users (generate, then the
# writer it calls) share one lock instead of blocking on themselves.
_HELD: dict[str, list] = {}


def held_lock_fds() -> list[int]:
    """File descriptors of the locks this process holds (a forked child closes them)."""
    return [fd for fd, _ in _HELD.values()]


def _holder_pid(fd: int, wait_s: float = 0.5) -> str:
    """The pid the holder wrote into the lock file; it writes it just after locking, so wait briefly."""
    deadline = time.monotonic() + wait_s
    while True:
        pid = os.pread(fd, 32, 0).decode(errors="replace").strip()
        if pid or time.monotonic() > deadline:
            return pid
        time.sleep(0.01)


class TargetLock:
    """Exclusive lock for writing `target` (a dataset path or a work folder).

    The lock file is `.NAME.lock` beside a dataset path, or `lock` inside a folder given
    with `inside=True`. Non-blocking: a second holder gets a CloudaugError naming the
    process that holds it. Re-entrant within one process.
    """

    def __init__(self, target: Path, inside: bool = False, what: str = "output"):
        target = Path(target)
        self.path = target / "lock" if inside else target.parent / f".{target.name}.lock"
        self.target, self.what = target, what
        self._fd: int | None = None

    def __enter__(self) -> "TargetLock":
        key = str(Path(os.path.realpath(self.path.parent)) / self.path.name)
        held = _HELD.get(key)
        if held is not None:
            held[1] += 1
            self._key = key
            return self
        while True:
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            except OSError as e:          # read-only filesystem, no permission, full inode table
                raise CloudaugError(f"{self.target}: cannot write the {self.what} here: {e.strerror}") from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                try:
                    pid = _holder_pid(fd)
                finally:
                    os.close(fd)
                raise CloudaugError(f"{self.target}: another cloudaug run (pid {pid or '?'}) is writing this "
                                    f"{self.what}; wait for it to finish") from None
            except OSError as e:          # a filesystem without locks (some network mounts): go on unlocked
                if e.errno not in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOTSUP, errno.EINVAL):
                    os.close(fd)
                    raise
                warnings.warn(f"{self.target}: this filesystem cannot lock files ({e.strerror}); two runs to the "
                              f"same {self.what} at once would not be stopped", CloudaugWarning, stacklevel=2)
            # the previous holder may have removed the file between our open and flock
            try:
                same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        try:                              # who holds it, for the other run's message
            os.ftruncate(fd, 0)
            os.pwrite(fd, str(os.getpid()).encode(), 0)
        except OSError:                   # a full disk: the lock holds all the same
            pass
        _HELD[key] = [fd, 1]
        self._key = key
        return self

    def __exit__(self, *exc) -> None:
        held = _HELD[self._key]
        held[1] -= 1
        if held[1] == 0:
            del _HELD[self._key]
            try:
                os.unlink(self.path)      # before unlocking: a waiter then re-checks the inode
            except OSError:
                pass
            os.close(held[0])
