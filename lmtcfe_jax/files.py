"""The library's files: reading .npz files (trees, policies) without ever running code from
them, writing any file atomically, and a set of files into a folder as one set."""

from __future__ import annotations

import contextlib
import errno
import os
import secrets
import shutil
import signal
import stat
import tempfile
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


@contextlib.contextmanager
def output_set(folder: str | os.PathLike, replaces: tuple[str, ...] = ()) -> Iterator[Path]:
    """Write a set of files into ``folder`` as one set: all of them or none.

    On entry, checks that ``folder`` is a folder (or does not exist yet) that can be
    written, and creates an empty temporary folder beside it (so a run fails here, before
    its work, where it could not write its results). Yields that temporary folder; the
    block writes the files there. When the block ends normally the files move into
    ``folder`` (the temporary folder is renamed onto it where it does not exist yet, else
    each file is renamed in, with SIGINT and SIGTERM held back for those renames), and the
    files named in ``replaces`` that the block did not write are removed from ``folder``
    (they belong to the previous set). When the block raises (KeyboardInterrupt included),
    the temporary folder is removed and ``folder`` is left as it was. Other files in
    ``folder`` are never touched. Raises OSError (NotADirectoryError, PermissionError, ...)
    naming the path where ``folder`` cannot be written."""
    folder = Path(os.path.abspath(folder))
    if folder.exists() and not folder.is_dir():
        raise NotADirectoryError(errno.ENOTDIR, "the output folder exists and is not a folder", str(folder))
    try:
        if folder.exists():
            with tempfile.TemporaryFile(dir=folder):   # writable (read-only folders and file systems fail here)
                pass
        folder.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f".{folder.name}.partial-", dir=folder.parent))
    except OSError as err:
        raise type(err)(err.errno, f"cannot write the output folder ({err.strerror})", str(folder)) from err
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(staging, 0o777 & ~umask)   # mkdtemp's 0700 would become the folder's
        yield staging
        with _signals_held():
            if not folder.exists():
                os.rename(staging, folder)
            else:
                written = {p.name for p in staging.iterdir()}
                for name in sorted(written):
                    os.replace(staging / name, folder / name)
                for name in set(replaces) - written:
                    with contextlib.suppress(FileNotFoundError):
                        os.unlink(folder / name)
                staging.rmdir()
        _fsync_folder(folder.parent)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


@contextlib.contextmanager
def _signals_held() -> Iterator[None]:
    """SIGINT and SIGTERM held back (delivered when the block ends) where the platform can
    (POSIX, main thread), so a Ctrl-C cannot land between two renames of one set."""
    held = {signal.SIGINT, signal.SIGTERM}
    try:
        old = signal.pthread_sigmask(signal.SIG_BLOCK, held)
    except (AttributeError, ValueError, OSError):   # no pthread_sigmask (Windows)
        yield
        return
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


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
