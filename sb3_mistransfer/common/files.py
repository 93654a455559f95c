"""
Atomic file writes: a failing write never leaves a partial file or damages an existing one.

The content goes to a temporary file next to the destination, renamed over it once complete. A writer killed
outright (``kill -9``, out of memory) cannot remove its temporary file, so the name records who wrote it
(``.<name>.<host>.<pid>.<random>.tmp``): the next write of the same destination on the same host removes the
temporary files whose process is gone, and never those of a writer still running.
"""

import errno
import hashlib
import os
import re
import socket
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO

_HOST = hashlib.sha256(socket.gethostname().encode()).hexdigest()[:8]


def _temporary_prefix(path: Path) -> str:
    return f".{path.name}."


def _process_is_running(pid: int) -> bool:
    try:
        os.kill(pid, 0)  # signal 0: no signal is sent, only the existence and permission checks are made
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # a process of another user holds this pid
    return True


def stale_temporaries(path: Path) -> list[Path]:
    """
    :param path: a destination of :func:`atomic_write`
    :return: temporary files of earlier writes of ``path`` on this host whose writing process no longer runs
    """
    if os.name != "posix" or not path.parent.is_dir():
        return []  # os.kill(pid, 0) is no existence check elsewhere: leave the files alone
    pattern = re.compile(re.escape(_temporary_prefix(path)) + rf"{_HOST}\.(\d+)\.[^.]+\.tmp")
    stale = []
    for candidate in path.parent.iterdir():
        match = pattern.fullmatch(candidate.name)
        if match is not None and not _process_is_running(int(match.group(1))):
            stale.append(candidate)
    return stale


def atomic_write(path: Path, write: Callable[[IO[bytes]], object]) -> None:
    """
    Write ``path`` through a temporary file in the same folder, renamed over ``path`` only once complete; first
    remove the temporary files that killed writers of ``path`` left behind.

    :param path: destination (its folder is created)
    :param write: writes the whole content to the binary stream it is given
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    for stale in stale_temporaries(path):
        try:
            stale.unlink()
        except OSError as error:  # removed concurrently by another writer, or not ours to remove
            if error.errno != errno.ENOENT and not isinstance(error, PermissionError):
                raise
    handle, temporary = tempfile.mkstemp(
        prefix=f"{_temporary_prefix(path)}{_HOST}.{os.getpid()}.", suffix=".tmp", dir=path.parent
    )
    try:
        with os.fdopen(handle, "wb") as stream:
            write(stream)
        # mkstemp creates the file 0600; give it the permissions a plain open() would (umask applied).
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(temporary, 0o666 & ~umask)
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
