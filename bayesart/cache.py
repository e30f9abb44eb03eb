"""On-disk cache of offline results (meshes, operators), as ``.npz`` without pickles."""

from __future__ import annotations

import os
import tempfile
import warnings
import zipfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

__all__ = ["atomic_path", "atomic_write_bytes", "build_lock", "cache_dir", "load_npz",
           "save_npz"]


def cache_dir(kind: str) -> Path:
    """The cache folder for ``kind``: ``$BAYESART_CACHE/kind`` (default ``~/.cache/bayesart``)."""
    root = Path(os.environ.get("BAYESART_CACHE", Path.home() / ".cache" / "bayesart"))
    path = root / kind
    path.mkdir(parents=True, exist_ok=True)
    return path


@contextmanager
def build_lock(path: str | Path) -> Iterator[None]:
    """Hold an exclusive lock on building ``path`` (a lock file beside it).

    Processes that build the same cache file (pytest-xdist or dask workers, two runs
    at once) take turns: the first builds, the others wait and then find the file.
    Check the cache again after taking the lock. Without ``fcntl`` (Windows) it
    does not lock.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield
        return
    with open(path.with_name(f".{path.name}.lock"), "a+b") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _umask() -> int:
    mask = os.umask(0o022)  # the only way to read it; set back at once
    os.umask(mask)
    return mask


@contextmanager
def atomic_path(path: str | Path, suffix: str = ".tmp") -> Iterator[Path]:
    """A temporary path beside ``path`` to write to; renamed to ``path`` when the block ends.

    The file gets the permissions a plain ``open`` would give (``0o666`` less the
    umask, ``-rw-r--r--`` under umask 022), not ``mkstemp``'s owner-only ``0o600``. An
    error in the block removes the temporary file and leaves ``path`` as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _atomic(path: Path, write) -> None:
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        write(fh)
        fh.flush()
        os.fsync(fh.fileno())


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file and a rename."""
    _atomic(Path(path), lambda fh: fh.write(data))


def save_npz(path: str | Path, arrays: dict[str, np.ndarray]) -> None:
    """Save arrays to ``path`` atomically (a kill never leaves half a file)."""
    _atomic(Path(path), lambda fh: np.savez(fh, **arrays))


def load_npz(path: str | Path) -> dict[str, np.ndarray] | None:
    """Load a cached ``.npz`` (no pickles), or ``None`` when absent or unreadable.

    A corrupt file is removed with a warning so that the caller rebuilds it.
    """
    path = Path(path)
    if not path.is_file():
        return None
    try:
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, KeyError) as exc:
        warnings.warn(f"cache file {path} is corrupt ({exc}); rebuilding it", stacklevel=2)
        path.unlink(missing_ok=True)
        return None
