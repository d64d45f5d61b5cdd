"""Atomic file writes: write to a temporary file in the same folder, then rename.

A reader never sees a half-written file, and an interrupted write leaves the previous
version in place. Files get the permissions the process's umask gives a new file (the
temporary file's own 0600 is not kept).
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, BinaryIO


def umask() -> int:
    """The process's umask (Linux reports it in /proc; elsewhere it is set and put back)."""
    try:
        with open("/proc/self/status", encoding="ascii") as status:
            for line in status:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def new_file_mode() -> int:
    """The permissions ``open(path, "w")`` would give a new file: 0666 less the umask."""
    return 0o666 & ~umask()


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike[str]) -> Iterator[BinaryIO]:
    """Open a binary file for writing that replaces ``path`` only when the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, new_file_mode())
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def prepare_output(path: str | os.PathLike[str]) -> Path:
    """Make sure ``path`` can be written, before any work that would write it.

    Its folder is created if missing; a path that is a folder, a folder that cannot be
    created, or one where no file can be created is refused.

    Raises
    ------
    DimctrlError
        Naming the path and why it cannot be written.
    """
    from dimctrl.errors import DimctrlError

    path = Path(path)
    if path.is_dir():
        raise DimctrlError(f"{path}: is a folder; give a file path")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".probe", dir=path.parent)
    except OSError as exc:
        raise DimctrlError(
            f"{path}: cannot write there ({exc.strerror or exc}: {exc.filename or path.parent})"
        ) from exc
    os.close(fd)
    os.unlink(probe)
    return path


def prepare_folder(path: str | os.PathLike[str]) -> Path:
    """Make sure files can be written in the folder ``path``, before any work that would write there.

    An existing folder is probed with a temporary file; a missing one is not created (only
    its parent folders are), its parent is probed instead. A path that is a file, or where
    nothing can be written, is refused.

    Raises
    ------
    DimctrlError
        Naming the path and why it cannot be written.
    """
    from dimctrl.errors import DimctrlError

    path = Path(path)
    if path.exists() and not path.is_dir():
        raise DimctrlError(f"{path}: is a file; give a folder")
    where = path if path.is_dir() else path.parent
    try:
        where.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".probe.", dir=where)
    except OSError as exc:
        raise DimctrlError(f"{path}: cannot write there ({exc.strerror or exc}: {exc.filename or where})") from exc
    os.close(fd)
    os.unlink(probe)
    return path


def write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Atomically write ``data`` to ``path``."""
    with atomic_open(path) as f:
        f.write(data)


def write_text(path: str | os.PathLike[str], text: str) -> None:
    """Atomically write UTF-8 ``text`` to ``path``."""
    write_bytes(path, text.encode("utf-8"))


def write_json(path: str | os.PathLike[str], obj: Any) -> None:
    """Atomically write ``obj`` as indented JSON (NaN and infinity are refused)."""
    write_text(path, json.dumps(obj, indent=2, allow_nan=False) + "\n")


def write_with(path: str | os.PathLike[str], writer: Callable[[BinaryIO], None]) -> None:
    """Atomically write ``path`` with ``writer(file)``, e.g. ``lambda f: torch.save(obj, f)``."""
    with atomic_open(path) as f:
        writer(f)
