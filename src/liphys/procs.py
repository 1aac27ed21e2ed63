"""Worker processes that cannot outlive the command that started them, and one writer
per output folder.

``die_with_parent`` is called first thing in every solver and render worker: Linux
sends the worker SIGKILL when its parent dies, whatever killed the parent (SIGKILL
included, which no handler in the parent sees). ``FolderLock`` is an advisory
``flock`` on ``FOLDER/.liphys-lock``: the kernel drops it when its holder dies, so the
lock of a killed run is never stale and the next command simply takes it.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import fcntl
import json
import os
import signal
import sys
import time
from pathlib import Path

from liphys.errors import LiphysError

PARENT_ENV = "LIPHYS_PARENT_PID"
LOCK_NAME = ".liphys-lock"
_PR_SET_PDEATHSIG = 1


class FolderBusyError(LiphysError):
    """Another liphys command is writing the same output folder."""


def die_with_parent(parent_pid: int | None = None) -> bool:
    """Ask the kernel to SIGKILL this process when its parent dies (Linux only; a no-op
    returning False elsewhere). ``parent_pid`` (default ``$LIPHYS_PARENT_PID``) closes the
    race where the parent died before this call: then this process exits at once."""
    if parent_pid is None and os.environ.get(PARENT_ENV, "").isdigit():
        parent_pid = int(os.environ[PARENT_ENV])
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) != 0:
            return False
    except (OSError, AttributeError):
        return False
    if parent_pid is not None and os.getppid() != parent_pid:
        os._exit(1)  # the parent is already gone: nobody would read our result
    return True


def pool_initializer(parent_pid: int, target: str, *args) -> None:
    """A process pool's initializer: ``die_with_parent`` first, then ``target``
    (``"module:function"``) with ``args``. It lives in this light module so a spawned
    worker is bound to its parent before it imports anything heavy."""
    die_with_parent(parent_pid)
    import importlib

    module, name = target.split(":")
    getattr(importlib.import_module(module), name)(*args)


def worker_env(**extra: str) -> dict[str, str]:
    """The environment of a worker started by this process (for ``die_with_parent``)."""
    return {**os.environ, PARENT_ENV: str(os.getpid()), **extra}


def holds_files(folder: Path) -> bool:
    """Whether ``folder`` holds anything besides a liphys lock file (which a command
    writes into its output folder before anything else) and the temporary files of
    liphys's atomic writes (``NAME.partial``, ``NAME.partial.png``) that a kill can
    leave before the first file is in place."""
    return any(p.name != LOCK_NAME and ".partial" not in p.name for p in Path(folder).iterdir())


class FolderLock:
    """Exclusive use of an output folder by one command (a context manager).

    The folder is created if missing (and removed again when the command leaves nothing
    in it but the lock). A second command on the same folder gets
    :class:`FolderBusyError` naming the holder's pid and command; a lock left by a
    killed command is free (the kernel released it) and is taken over.
    """

    def __init__(self, folder, command: str = ""):
        self.folder = Path(folder)
        self.command = command or " ".join(sys.argv)
        self._fd: int | None = None
        self._made = False  # whether acquire() created the folder

    @property
    def path(self) -> Path:
        return self.folder / LOCK_NAME

    def acquire(self) -> FolderLock:
        if self.folder.exists() and not self.folder.is_dir():
            raise LiphysError(f"{self.folder} exists and is not a folder; choose another --out")
        self._made = not self.folder.exists()
        self.folder.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            os.close(fd)
            if e.errno not in (errno.EWOULDBLOCK, errno.EACCES):
                raise
            raise FolderBusyError(
                f"{self.folder} is in use by another liphys command ({self._holder()}); "
                "wait for it to finish, or choose another output folder"
            ) from None
        os.ftruncate(fd, 0)
        info = {"pid": os.getpid(), "command": self.command, "since": time.time()}
        os.write(fd, json.dumps(info).encode())
        self._fd = fd
        return self

    def _holder(self) -> str:
        try:
            info = json.loads(self.path.read_text() or "{}")
        except (OSError, ValueError):
            return "holder unknown"
        since = time.strftime("%H:%M:%S", time.localtime(info.get("since", 0)))
        return f"pid {info.get('pid', '?')} since {since}: {info.get('command', '?')}"

    def release(self) -> None:
        if self._fd is not None:
            with contextlib.suppress(OSError):
                fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None
            if self._made:  # a refused command leaves no folder behind
                with contextlib.suppress(OSError):
                    if [p.name for p in self.folder.iterdir()] == [LOCK_NAME]:
                        self.path.unlink()
                        self.folder.rmdir()

    def __enter__(self) -> FolderLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
