"""One writer per run directory: a lock file holding the trainer's pid and host.

The lock is an advisory `flock` on `<run_dir>/train.lock`, which the kernel releases
when its process dies (kill -9 included), so a lock left behind by a dead trainer is
recognised as free without guessing from pids. The file's JSON (pid, host, start time)
only names the holder in messages. Where the filesystem has no flock (some network
mounts), the lock falls back to checking whether the recorded pid still runs on this
host. Evaluation and rendering only read a run and take no lock.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import socket
import time
from typing import Callable, Optional

from cheaper_nerf_tf.errors import RunDirError, RunLocked

LOCK_FILE = "train.lock"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


class RunLock:
    """Exclusive right to train into run_dir; a context manager.

    acquire() raises RunLocked naming the live holder; a lock whose holder is gone is
    taken over with a one-line notice through `log`.
    """

    def __init__(self, run_dir: str, log: Callable[[str], None] = print):
        self.run_dir = run_dir
        self.path = os.path.join(run_dir, LOCK_FILE)
        self.log = log
        self._fd: Optional[int] = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def _read_holder(self, fd: int) -> dict:
        try:
            os.lseek(fd, 0, os.SEEK_SET)
            data = os.read(fd, 4096).decode("utf-8", "replace")
            holder = json.loads(data) if data.strip() else {}
            return holder if isinstance(holder, dict) else {}
        except (OSError, ValueError):
            return {}

    def acquire(self) -> "RunLock":
        if self.held:
            return self
        try:
            os.makedirs(self.run_dir, exist_ok=True)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise RunDirError(f"cannot write to the run directory {self.run_dir} "
                              f"({e.strerror or e}): choose a writable --run_dir") from None
        holder = self._read_holder(fd)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                os.close(fd)
                raise RunLocked(self._held_message(holder)) from None
            # no flock here: fall back to the recorded pid
            if holder and holder.get("host") == socket.gethostname() and \
                    holder.get("pid") != os.getpid() and _pid_alive(int(holder.get("pid", 0))):
                os.close(fd)
                raise RunLocked(self._held_message(holder)) from None
        if holder.get("pid") and holder.get("pid") != os.getpid():
            self.log(f"taking over the lock of {self.run_dir} left by pid {holder['pid']} on "
                     f"{holder.get('host', '?')} (since {holder.get('started', '?')}), which "
                     "no longer holds it: that run was killed or crashed")
        record = {"pid": os.getpid(), "host": socket.gethostname(),
                  "started": time.strftime("%Y-%m-%d %H:%M:%S")}
        try:
            os.ftruncate(fd, 0)
            os.lseek(fd, 0, os.SEEK_SET)
            os.write(fd, json.dumps(record).encode())
            os.fsync(fd)
        except OSError as e:
            os.close(fd)
            raise RunDirError(f"cannot write the lock file {self.path} ({e.strerror or e}): "
                              "the disk may be full; choose another --run_dir") from None
        self._fd = fd
        return self

    def _held_message(self, holder: dict) -> str:
        who = (f"pid {holder.get('pid', '?')} on {holder.get('host', '?')}, started "
               f"{holder.get('started', '?')}") if holder else "another process"
        return (f"{self.run_dir} is being trained by {who}: wait for it to finish or stop "
                "it, or train into another --run_dir")

    def release(self) -> None:
        if self._fd is None:
            return
        try:
            os.ftruncate(self._fd, 0)  # an empty file: free, and nobody to name
            fcntl.flock(self._fd, fcntl.LOCK_UN)
        except OSError:
            pass
        os.close(self._fd)
        self._fd = None

    def __enter__(self) -> "RunLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
