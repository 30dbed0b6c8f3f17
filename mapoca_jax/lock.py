"""One writer per run folder: ``RUN/.lock``, held with ``fcntl.flock`` while a
process trains (or resumes, or overwrites) the run, and removed when it ends.

The lock file records the holder's pid and host. A second process that finds the
lock held stops with one line naming them (``LockError``). The kernel releases a
``flock`` when its process dies, so a lock file left by a killed process is not
held: the next process takes it over and says whose it was.
"""

from __future__ import annotations

import fcntl
import os
import socket
import sys

LOCK_FILE = ".lock"


class LockError(ValueError):
    """The run folder is in use by another process."""


class RunLock:
    """``acquire()`` takes ``folder/.lock`` (creating the folder), ``release()``
    gives it back; both may be called more than once."""

    def __init__(self, folder: str):
        self.folder = folder
        self.path = os.path.join(folder, LOCK_FILE)
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self) -> None:
        if self.held:
            return
        os.makedirs(self.folder, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read(fd)
            os.close(fd)
            raise LockError(
                f"run folder {self.folder} is in use by {holder or 'another process'} "
                f"(it holds {self.path}); wait for it to end or stop it"
            ) from None
        stale = _read(fd)
        if stale:
            print(f"taking over the lock of {stale}, which has ended ({self.path})", file=sys.stderr)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()} {socket.gethostname()}\n".encode(), 0)
        self._fd = fd

    def release(self) -> None:
        if self._fd is None:
            return
        os.unlink(self.path)  # before the unlock: a process that finds no file makes its own
        fcntl.flock(self._fd, fcntl.LOCK_UN)
        os.close(self._fd)
        self._fd = None


def _read(fd: int) -> str:
    """``process PID on HOST`` from a lock file's contents ('' when empty)."""
    words = os.pread(fd, 256, 0).decode(errors="replace").split()
    if len(words) >= 2:
        return f"process {words[0]} on {words[1]}"
    return f"process {words[0]}" if words else ""
