"""Atomic file writes: all of the new content under the final name, or the old file untouched.

Every write goes to a temporary file in the destination's directory (``.<name>.<random>.tmp<suffix>``,
so a writer that goes by the suffix still sees it), which is fsynced and then renamed over
the destination with ``os.replace`` (atomic on POSIX), and the directory is fsynced. A kill,
a crash or a full disk therefore never leaves a truncated file under the final name: a
reader sees the previous version or the new one. The temporary file is removed on failure.

A failed write raises ``FileWriteError`` (an ``OSError`` with the errno of the cause and
``filename`` = the destination, not the temporary file), so a message can say which file
could not be written: ``No space left on device while writing /runs/x/plan.json``.

* ``atomic_write_bytes(path, data)`` / ``atomic_write_text(path, text)``: the whole content at once.
* ``atomic_open(path, mode)``: a file object for writers that stream (csv, savefig to a file).
* ``atomic_path(path)``: a temporary path for writers that insist on a path (np.savetxt, XML
  writers, tifffile); the file is published when the ``with`` block ends without an error.
"""

from __future__ import annotations

import os
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Iterator, Union

PathLike = Union[str, "os.PathLike[str]"]

__all__ = ["FileWriteError", "atomic_write_bytes", "atomic_write_text", "atomic_open", "atomic_path",
           "write_all"]


class FileWriteError(OSError):
    """Writing ``filename`` failed (errno and strerror of the cause, e.g. ENOSPC)."""

    def __str__(self) -> str:
        return f"{self.strerror or 'write failed'} while writing {self.filename}"


def write_error(exc: OSError, path: PathLike) -> FileWriteError:
    """``exc`` (a failed write) as a FileWriteError naming ``path``."""
    if isinstance(exc, FileWriteError) and exc.filename == os.fspath(path):
        return exc
    return FileWriteError(exc.errno, exc.strerror or str(exc), os.fspath(path))


def _umask() -> int:
    try:  # Linux: read it without changing it
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


#: Mode of a new file: what ``open`` would give (mkstemp's temporary files are 0600).
_FILE_MODE = 0o666 & ~_umask()


def write_all(fd: int, data: bytes) -> None:
    """``os.write`` until all of ``data`` is written (a write may be short)."""
    view = memoryview(data)
    while view:
        n = os.write(fd, view)
        if n <= 0:  # pragma: no cover - a regular file does not do this
            raise OSError(5, "short write")
        view = view[n:]


def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:  # not supported by every file system: the rename itself is done
        pass
    finally:
        os.close(fd)


@contextmanager
def atomic_path(path: PathLike) -> Iterator[Path]:
    """A temporary path beside ``path`` to write to; on leaving the block without an error it is
    fsynced and renamed to ``path``, on an error it is removed. An OSError of the writer
    (one naming no file or the temporary file) comes out as FileWriteError naming ``path``."""
    dest = Path(path)
    try:
        dest.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(dir=dest.parent, prefix=f".{dest.name}.", suffix=".tmp" + dest.suffix)
        os.close(fd)
    except OSError as exc:
        raise write_error(exc, dest) from exc
    tmp = Path(tmp_name)
    try:
        yield tmp
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)  # the content, before the name points at it
            os.fchmod(fd, _FILE_MODE)
        finally:
            os.close(fd)
        os.replace(tmp, dest)
    except BaseException as exc:
        try:
            tmp.unlink()
        except OSError:
            pass
        if isinstance(exc, OSError) and exc.filename in (None, tmp_name, str(dest)):
            raise write_error(exc, dest) from exc
        raise
    _fsync_dir(dest.parent)


@contextmanager
def atomic_open(path: PathLike, mode: str = "w", **kwargs) -> Iterator[IO]:
    """``open(tmp, mode, **kwargs)`` of a temporary file that becomes ``path`` when the block ends
    without an error (``mode``: "w" or "wb"; kwargs as for ``open``: encoding, newline)."""
    if mode not in ("w", "wb", "wt"):
        raise ValueError(f"atomic_open: mode {mode!r} (only a new file is written: 'w' or 'wb')")
    with atomic_path(path) as tmp:
        with open(tmp, mode, **kwargs) as fh:
            yield fh


def atomic_write_bytes(path: PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path."""
    with atomic_path(path) as tmp:
        fd = os.open(tmp, os.O_WRONLY | os.O_TRUNC)
        try:
            write_all(fd, bytes(data))
        finally:
            os.close(fd)
    return Path(path)


def atomic_write_text(path: PathLike, text: str, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` atomically (encoded with ``encoding``, newlines as given)."""
    return atomic_write_bytes(path, text.encode(encoding))
