"""One process owns a run folder while it trains: it holds an advisory lock on
`<folder>/.lock` (the filelock package: released by the system if the process dies), and
a second run into the same folder is refused, naming the folder and the owner recorded
in `<folder>/.lock.owner`. The lock is reentrant within a process (gave.train's command
line takes it before reading the checkpoint it resumes; train() takes it again)."""

import contextlib
import csv
import os
import shutil
import socket
import sys
import time

import filelock

from .errors import UserError

LOCK, OWNER = ".lock", ".lock.owner"
_held = {}  # real path of a folder -> how many times this process holds it


class RunFolderBusy(UserError):
    """Another process trains into this run folder."""


class NotWritable(UserError):
    """An output folder that cannot be written (checked before the work, not after it)."""


def _file_in_the_way(folder):
    """The path of `folder` or of a folder above it that is a file, else None."""
    path = os.path.abspath(folder)
    while path and not os.path.isdir(path):
        if os.path.lexists(path):
            return path
        parent = os.path.dirname(path)
        if parent == path:
            break
        path = parent
    return None


def require_writable(folder, option="--out"):
    """Makes `folder` if missing and checks that a file can be written there; what is in
    the way (a file of its name or above it, no permission, a name too long) is a
    NotWritable naming the option."""
    blocker = _file_in_the_way(folder)
    if blocker:
        where = "is a file" if blocker == os.path.abspath(folder) else f"is below {blocker}, which is a file"
        raise NotWritable(f"{option} {folder}: {where}, not a folder")
    probe = os.path.join(folder, f".write-test-{os.getpid()}")
    try:
        os.makedirs(folder, exist_ok=True)
        with open(probe, "w", encoding="utf-8"):
            pass
        os.remove(probe)
    except OSError as e:
        raise NotWritable(f"{option} {folder}: cannot write there ({e.strerror or e})") from None


def _owner(folder):
    try:
        with open(os.path.join(folder, OWNER), encoding="utf-8") as f:
            return f.read().strip() or "owner unknown"
    except OSError:
        return "owner unknown"


@contextlib.contextmanager
def owned(folder):
    """Holds `folder` for the block (made if missing: removed again at the end if the block
    left nothing else in it), or raises RunFolderBusy at once."""
    key = os.path.realpath(folder)
    if key in _held:
        _held[key] += 1
        try:
            yield
        finally:
            _held[key] -= 1
        return
    created = not os.path.isdir(folder)
    require_writable(folder)  # makes it
    lock = filelock.FileLock(os.path.join(folder, LOCK), timeout=0)
    try:
        lock.acquire()
    except filelock.Timeout:
        raise RunFolderBusy(f"{folder} is in use by another run ({_owner(folder)}): one process trains into a "
                            f"folder at a time; wait for it to end or choose another --out") from None
    owner = os.path.join(folder, OWNER)
    with open(owner + ".tmp", "w", encoding="utf-8") as f:
        f.write(f"pid {os.getpid()} on {socket.gethostname()} since {time.strftime('%Y-%m-%d %H:%M:%S')}: "
                f"{' '.join(sys.argv)[:200]}\n")
    os.replace(owner + ".tmp", owner)
    _held[key] = 1
    try:
        yield
    finally:
        del _held[key]
        with contextlib.suppress(OSError):
            os.remove(owner)
        lock.release()
        if created and set(os.listdir(folder)) <= {LOCK}:  # nothing was written: leave no folder behind
            shutil.rmtree(folder, ignore_errors=True)


def keep_rows_until(path, step):
    """Keeps the rows of a run's CSV log (log.csv, curve.csv: the step first) up to `step`,
    rewritten atomically: a resumed run logs the later steps again."""
    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.reader(f))
    keep = rows[:1] + [r for r in rows[1:] if r and r[0].isdigit() and int(r[0]) <= step]
    if len(keep) == len(rows):
        return
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w", newline="", encoding="utf-8") as f:
        csv.writer(f).writerows(keep)
    os.replace(tmp, path)
