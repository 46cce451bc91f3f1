"""One nightbake at a time on an output folder.

Two commands on one ``--out`` would each read the manifest, work, and write it
back: the second to finish drops what the first recorded, and outputs no longer
match their hashes. So a command holds an exclusive lock (``flock`` on
``OUT/.nightbake.lock``) from before it reads the manifest until it exits; the
kernel releases it when the process ends, however it ends. A second command
waits for it, then runs. Holding the lock also makes it safe to delete the
temporary files that a killed command left behind.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from nightbake.core.imageio import stale_partials
from nightbake.errors import NightbakeError

LOCK_NAME = ".nightbake.lock"
WAIT_S = 3600.0  # how long a second command waits for the first before it gives up
POLL_S = 0.2


def prepare_folder(out: Path) -> None:
    """Create the output folder, or say why it cannot be one."""
    try:
        out.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise NightbakeError("is a file, not a folder: choose another --out", out) from None
    except OSError as e:
        raise NightbakeError(f"cannot create the output folder: {e.strerror}", out) from None
    if not os.access(out, os.W_OK | os.X_OK):
        raise NightbakeError("the output folder is not writable (read-only or no permission)", out)


def _try_lock(fd: int) -> bool:
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except BlockingIOError:
        return False


@contextlib.contextmanager
def locked(out: Path, say: Callable[[str], None], wait_s: float | None = None) -> Iterator[None]:
    """Hold the output folder's lock for the ``with`` block (waiting up to ``wait_s`` for another
    command to finish, and telling ``say`` so), and remove the temporary files of killed runs."""
    prepare_folder(out)
    path = out / LOCK_NAME
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as e:
        raise NightbakeError(f"cannot open the lock file: {e.strerror}", path) from None
    try:
        if not _try_lock(fd):
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            say(f"waiting for another nightbake on {out} (pid {holder})…")
            deadline = time.monotonic() + (WAIT_S if wait_s is None else wait_s)
            while not _try_lock(fd):
                if time.monotonic() > deadline:
                    raise NightbakeError(f"another nightbake (pid {holder}) is still working on this folder; "
                                         "try again when it is done", out)
                time.sleep(POLL_S)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        for p in stale_partials(out):  # no one else writes here while we hold the lock
            p.unlink(missing_ok=True)
        yield
    finally:
        os.close(fd)  # releases the lock
