"""The library's files: reading .npz files (trees, policies) without ever running code from
them, and writing any file atomically."""

from __future__ import annotations

import contextlib
import os
import secrets
import stat
from pathlib import Path
from typing import Iterator

import numpy as np


def read_arrays(path: str | os.PathLike, error: type[Exception], kind: str) -> dict[str, np.ndarray]:
    """Every array of the .npz at ``path``, read with pickle disabled.

    A file that cannot be opened raises the OSError of opening it (FileNotFoundError,
    PermissionError, IsADirectoryError); a file that opens but is not a readable .npz (not a
    zip, damaged, truncated, a plain .npy, pickled or object arrays, whatever the reader
    raises on it) raises ``error`` naming ``path`` and ``kind``."""
    with open(path, "rb") as fh:
        try:
            data = np.load(fh, allow_pickle=False)
            if isinstance(data, np.lib.npyio.NpzFile):
                with data:
                    return {k: data[k] for k in data.files}
        except Exception as err:  # zlib.error, BadZipFile, NotImplementedError, ValueError, ...
            raise error(f"{path}: not a readable {kind} file ({type(err).__name__}: {err})") from err
    raise error(f"{path}: not a readable {kind} file (a single .npy array, expected an .npz archive)")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Write ``path`` all at once or not at all.

    Yields a temporary path in the same folder, with the same suffix as ``path`` (so writers
    that look at or append a suffix, ``np.savez`` or ``savefig``, leave it as it is). The
    block writes the file there by name. When the block ends normally the temporary file is
    flushed to disk and renamed onto ``path`` (``os.replace``, atomic on one file system),
    taking the permissions of the file it replaces (new files get the umask's). When the block
    raises, or the flush or rename fails, the temporary file is removed, ``path`` is left as
    it was and the exception propagates.

    Example::

        with atomic_path("fig.png") as tmp:
            figure.savefig(tmp)
    """
    path = Path(path)
    folder = path.parent
    while True:
        tmp = folder / f".{path.name}.{secrets.token_hex(4)}.tmp{path.suffix}"
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        except FileExistsError:
            continue
        os.close(fd)
        break
    try:
        with contextlib.suppress(FileNotFoundError):
            os.chmod(tmp, stat.S_IMODE(os.stat(path).st_mode))
        yield tmp
        fd = os.open(tmp, os.O_RDWR)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    _fsync_folder(folder)


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "wb", **kwargs) -> Iterator:
    """``open(path, mode)`` for writing, atomically (see :func:`atomic_path`): the file
    object writes a temporary file that replaces ``path`` once the block ends normally."""
    if mode not in ("w", "wb", "wt"):
        raise ValueError(f"atomic_open writes a whole new file: mode must be 'w', 'wt' or 'wb', "
                         f"got {mode!r}")
    with atomic_path(path) as tmp, open(tmp, mode, **kwargs) as fh:
        yield fh


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_path`)."""
    with atomic_open(path, "wb") as fh:
        fh.write(data)


def atomic_write_text(path: str | os.PathLike, text: str, encoding: str = "utf-8") -> None:
    """Write ``text`` to ``path`` atomically (see :func:`atomic_path`)."""
    with atomic_open(path, "w", encoding=encoding) as fh:
        fh.write(text)


def _fsync_folder(folder: Path) -> None:
    """Flush a folder's entry list (the rename) to disk where the platform allows it."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # Windows cannot open folders; the rename is durable there anyway
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
