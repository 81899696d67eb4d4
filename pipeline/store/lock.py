"""One writer per store: an exclusive `flock` on `_lock.json` in the store, naming its holder's pid and host.

`store_lock` is held for the whole of an extraction or a `--verify`. A second writer refuses with one line naming
the holder. The kernel drops a `flock` when its process dies, so a lock file left by a killed writer is stale:
it is taken over, and the takeover is logged with the dead holder's pid. The file is removed on every exit that
runs Python code (return, exception, Ctrl-C); after a SIGKILL it stays, unlocked, until the next writer.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import socket
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from pipeline.common.errors import InputError

log = logging.getLogger(__name__)
LOCK_FILE = "_lock.json"


def _holder(path: Path) -> dict:
    try:
        info = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return info if isinstance(info, dict) else {}


def pid_alive(pid: object) -> bool:
    if not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _acquire(path: Path) -> int:
    """An fd holding the exclusive lock on `path` (the file as it is now on disk), or InputError naming the holder."""
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            h = _holder(path)
            raise InputError(
                path.parent,
                f"another extraction holds this store (pid {h.get('pid', '?')} on host {h.get('host', '?')}, "
                f"lock file {LOCK_FILE}); wait for it to finish",
            ) from None
        try:
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if same:  # else the holder removed the file between our open and flock: lock the new one
            return fd
        os.close(fd)


@contextmanager
def store_lock(store: Path) -> Iterator[None]:
    """Hold the store's writer lock for the body; InputError (one line) if another live process holds it."""
    path = Path(store) / LOCK_FILE
    fd = _acquire(path)
    try:
        old, host = _holder(path), socket.gethostname()
        if old.get("pid") not in (None, os.getpid()):
            dead = old.get("host") == host and not pid_alive(old.get("pid"))
            log.info(
                "%s: took over a stale lock of pid %s on %s%s",
                store,
                old.get("pid"),
                old.get("host"),
                " (not running)" if dead else "",
            )
        data = json.dumps({"pid": os.getpid(), "host": host}).encode()
        os.ftruncate(fd, 0)
        os.pwrite(fd, data, 0)
        os.fsync(fd)
        yield
    finally:
        try:
            path.unlink(missing_ok=True)
        finally:
            os.close(fd)
