"""Writing to disk safely: one writer per folder, files that appear whole, a full disk named.

- :func:`folder_lock`: an exclusive lock on an output folder (``{folder}/.zebrajax.lock``, an
  ``flock`` on that file holding the pid, host, command and start time of the writer).  A
  second process stops at once with :class:`FolderLocked`, which names the folder and the
  holder.  The kernel drops an ``flock`` when its process dies, however it dies, so a lock left
  by a killed process is free to take: the file still names the dead holder (a clean exit
  empties it), and the new writer takes it over with a warning.  Re-entrant within a process
  (train locks its workdir, then the synthesis it runs locks the dataset folder, ...).
- :func:`write_bytes`, :func:`write_text`, :func:`write_json`, :func:`write_image`: a file
  appears whole or not at all (written to ``.tmp``, flushed, renamed); a write that fails for
  lack of space removes its partial file and raises :class:`DiskFull`, which names the folder,
  the bytes the write needed and the bytes free, and says that the same command resumes.
- :func:`disk_full_guard`: the same translation around writes done by others (Orbax).

Readers (evaluate, predict) take no lock: every file they read is renamed into place whole.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import socket
import sys
import time

import cv2
import numpy as np

LOCK_FILE = ".zebrajax.lock"
_NO_SPACE = (errno.ENOSPC, errno.EDQUOT)

# The locks this process holds: {folder realpath: [open file, depth]}.  An ``flock`` belongs to
# an open file, so a second open of the same lock file in this process would conflict with the
# first: nested locks of one folder reuse the held one.
_HELD: dict[str, list] = {}


class FolderLocked(RuntimeError):
    """Another live process writes to this folder."""


class DiskFull(OSError):
    """A write failed for lack of space; nothing partial was left behind."""

    def __init__(self, folder: str, needed: int | None, what: str = "a file"):
        self.folder, self.needed, self.what = folder, needed, what
        free = free_bytes(folder)
        need = "" if needed is None else f" needs {_size(needed)}"
        have = "" if free is None else f" ({_size(free)} free)"
        super().__init__(errno.ENOSPC, f"disk full: {what} in {folder}{need}{have}; free "
                                       "space and rerun: it resumes")

    def __str__(self) -> str:
        return self.strerror

    def __reduce__(self):  # raised in a worker process, re-raised in the parent
        return DiskFull, (self.folder, self.needed, self.what)


def _size(n: int) -> str:
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= scale:
            return f"{n / scale:.1f} {unit}"
    return f"{n} bytes"


def free_bytes(folder: str) -> int | None:
    """Bytes free to this user on the file system of ``folder`` (its nearest existing parent)."""
    path = os.path.abspath(folder)
    while not os.path.exists(path) and os.path.dirname(path) != path:
        path = os.path.dirname(path)
    try:
        st = os.statvfs(path)
    except OSError:
        return None
    return st.f_bavail * st.f_frsize


# how a full disk reads where it is not an OSError (TensorStore, under Orbax: a ValueError)
_NO_SPACE_TEXT = ("No space left on device", "os_error_code='28'", "Disk quota exceeded")


def is_disk_full(e: BaseException) -> bool:
    """Whether ``e`` is a write that failed for lack of space."""
    if isinstance(e, OSError) and e.errno in _NO_SPACE:
        return True
    return not isinstance(e, OSError) and any(t in str(e) for t in _NO_SPACE_TEXT)


def _holder(text: str) -> dict:
    try:
        return json.loads(text) if text.strip() else {}
    except ValueError:
        return {"pid": "?", "host": "?", "command": text.strip()[:60]}


def _describe(h: dict) -> str:
    since = time.strftime("%Y-%m-%d %H:%M", time.localtime(h["since"])) if "since" in h else "?"
    return (f"pid {h.get('pid', '?')} on {h.get('host', '?')} ({h.get('command', '?')}, "
            f"since {since})")


@contextlib.contextmanager
def folder_lock(folder: str, command: str):
    """Hold the exclusive lock of ``folder`` (created if absent) while the block runs."""
    key = os.path.realpath(folder)
    if key in _HELD:
        _HELD[key][1] += 1
        try:
            yield
        finally:
            _HELD[key][1] -= 1
        return
    os.makedirs(folder, exist_ok=True)
    path = os.path.join(folder, LOCK_FILE)
    f = open(path, "a+")
    try:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as e:
        f.seek(0)
        holder = _holder(f.read())
        f.close()
        if e.errno not in (errno.EWOULDBLOCK, errno.EACCES, errno.EAGAIN):
            raise
        raise FolderLocked(f"{folder} is in use by {_describe(holder)}; wait for it to finish "
                           f"or stop it") from None
    f.seek(0)
    previous = _holder(f.read())
    if previous:
        print(f"warning: taking over the lock of {folder} left by {_describe(previous)}, "
              "which is no longer running", file=sys.stderr)
    f.seek(0)
    f.truncate()
    f.write(json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "command": command,
                        "since": time.time()}))
    f.flush()
    _HELD[key] = [f, 1]
    try:
        yield
    finally:
        del _HELD[key]
        f.seek(0)
        f.truncate()  # a clean exit: an empty lock file (a dead holder leaves its name)
        f.flush()
        fcntl.flock(f.fileno(), fcntl.LOCK_UN)
        f.close()


def holds_lock(folder: str) -> bool:
    """Whether this process holds the lock of ``folder``."""
    return os.path.realpath(folder) in _HELD


@contextlib.contextmanager
def disk_full_guard(folder: str, needed: int | None = None, what: str = "a file"):
    """Turn a lack-of-space ``OSError`` raised in the block into :class:`DiskFull`."""
    try:
        yield
    except DiskFull:
        raise
    except OSError as e:
        if is_disk_full(e):
            raise DiskFull(folder, needed, what) from e
        raise


def _write_file(path: str, data: bytes) -> None:
    """The one place where the helpers below write bytes (tests make it fail on demand)."""
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def write_bytes(path: str, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically; a full disk raises :class:`DiskFull`."""
    folder = os.path.dirname(os.path.abspath(path))
    root, ext = os.path.splitext(path)
    tmp = f"{root}.tmp{ext}"
    with disk_full_guard(folder, len(data), os.path.basename(path)):
        os.makedirs(folder, exist_ok=True)
        try:
            _write_file(tmp, data)
        except BaseException:
            with contextlib.suppress(OSError):
                os.remove(tmp)
            raise
        os.replace(tmp, path)


def write_text(path: str, text: str) -> None:
    write_bytes(path, text.encode())


def write_json(path: str, obj, indent: int | None = 1) -> None:
    write_bytes(path, json.dumps(obj, indent=indent).encode())


def write_image(path: str, img: np.ndarray, params=()) -> None:
    """Encode ``img`` (OpenCV's BGR order) by ``path``'s extension and write it atomically."""
    ok, buf = cv2.imencode(os.path.splitext(path)[1] or ".png", img, list(params))
    if not ok:
        raise ValueError(f"cannot encode an image of shape {img.shape}, dtype {img.dtype} for "
                         f"{path}")
    write_bytes(path, buf.tobytes())
