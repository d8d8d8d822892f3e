"""Writing to disk safely: one writer per folder, files that appear whole, a full disk named.

- :func:`folder_lock`: an exclusive lock on an output folder (``{folder}/.zebrajax.lock``, an
  ``flock`` on that file holding the pid, host, command and start time of the writer).  A
  second process stops at once with :class:`FolderLocked`, which names the folder and the
  holder.  The kernel drops an ``flock`` when its process dies, however it dies, so a lock left
  by a killed process is free to take: the file still names the dead holder (a clean exit
  empties it), and the new writer takes it over with a warning.  Re-entrant within a process
  (train locks its workdir, then the synthesis it runs locks the dataset folder, ...).
- :func:`write_bytes`, :func:`write_text`, :func:`write_json`, :func:`write_image`,
  :func:`write_figure`: a file appears whole or not at all (written to a unique temporary
  beside it, fsynced, renamed, the folder fsynced); a write that fails removes its temporary,
  and one that fails for lack of space raises :class:`DiskFull`, which names the folder, the
  bytes the write needed and the bytes free, and says that the same command resumes.  A
  temporary left by a killed writer is removed by :func:`sweep_temporaries` at the next start.
- :func:`read_json_result`: a resumable result (``results.json``) that a kill or a full disk
  left unreadable is named in a warning and redone, not taken as done.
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
import tempfile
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
        sweep_temporaries(folder)  # what that writer left half-written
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


TMP_SUFFIX = ".zjtmp"  # a temporary is ".{name}.{host}.{pid}.{random}.zjtmp" beside its target


def _temporary(path: str) -> tuple[int, str]:
    """A new temporary file beside ``path`` (``mkstemp``: unique, so two writers of one path
    never share one), named after this host and process so that :func:`sweep_temporaries`
    knows whether its writer is alive."""
    folder, name = os.path.split(os.path.abspath(path))
    host = socket.gethostname().replace(".", "_")
    return tempfile.mkstemp(prefix=f".{name}.{host}.{os.getpid()}.", suffix=TMP_SUFFIX,
                            dir=folder)


def fsync_folder(folder: str) -> None:
    """Make a rename in ``folder`` durable (a rename is not, until its folder is synced)."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    except OSError as e:  # some file systems cannot sync a folder; the file itself was synced
        if e.errno not in (errno.EINVAL, errno.ENOTSUP, errno.EBADF):
            raise
    finally:
        os.close(fd)


def write_bytes(path: str, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically and durably: a unique temporary beside it (removed
    on any failure), written, fsynced, renamed over ``path``, the folder fsynced.  A full disk
    raises :class:`DiskFull`."""
    folder = os.path.dirname(os.path.abspath(path))
    with disk_full_guard(folder, len(data), os.path.basename(path)):
        os.makedirs(folder, exist_ok=True)
        fd, tmp = _temporary(path)
        try:
            os.close(fd)
            _write_file(tmp, data)
            os.replace(tmp, path)
        except BaseException:
            with contextlib.suppress(OSError):
                os.remove(tmp)
            raise
        fsync_folder(folder)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def sweep_temporaries(folder: str) -> list[str]:
    """Remove the temporaries (:data:`TMP_SUFFIX`) under ``folder`` whose writer, a process of
    this host, is no longer running (a SIGKILL leaves its temporary behind); a live writer's
    are kept.  Returns the removed paths.  Called where a writer starts: :func:`folder_lock`
    and the resumable result folders."""
    host = socket.gethostname().replace(".", "_")
    removed = []
    if not os.path.isdir(folder):
        return removed
    for root, _, files in os.walk(folder):
        for name in files:
            if not (name.startswith(".") and name.endswith(TMP_SUFFIX)):
                continue
            parts = name[:-len(TMP_SUFFIX)].rsplit(".", 3)  # .{name}, host, pid, random
            if len(parts) != 4 or parts[1] != host or not parts[2].isdigit():
                continue
            if int(parts[2]) != os.getpid() and not _alive(int(parts[2])):
                with contextlib.suppress(OSError):
                    os.remove(os.path.join(root, name))
                    removed.append(os.path.join(root, name))
    return removed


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


def write_figure(path: str, fig, **savefig_kw) -> None:
    """A matplotlib figure saved atomically (rendered in memory, then :func:`write_bytes`)."""
    import io

    buf = io.BytesIO()
    fmt = os.path.splitext(path)[1].lstrip(".") or "png"
    fig.savefig(buf, format=fmt, **savefig_kw)
    write_bytes(path, buf.getvalue())


def read_json_result(path: str):
    """A resumable step's ``results.json``: its content, or None where it is absent or cannot
    be read (truncated by a kill, empty after a full disk): then a warning names the file and
    the step is to be redone."""
    if not os.path.isfile(path):
        return None
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError) as e:
        print(f"warning: {path} is unreadable ({type(e).__name__}, a kill or a full disk "
              "mid-write?); redoing that step", file=sys.stderr)
        return None
