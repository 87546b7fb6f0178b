"""Content-addressed blob store: ``<root>/<sha[:2]>/<sha>``, written atomically.

A blob is written to a temporary file *in the store's own directory* (``.tmp-*``), flushed
and fsync'ed, then renamed into place with :func:`os.replace`, so a crash never leaves a
half-written file under a real name. Leftover ``.tmp-*`` files are removed by
:meth:`BlobStore.clean_temp` at start-up.
"""

from __future__ import annotations

import errno
import hashlib
import os
import re
import tempfile
from pathlib import Path
from typing import BinaryIO, Protocol

__all__ = ["BlobStore", "Blobs", "open_blob_store", "TooLarge", "disk_full", "DISK_FULL_ERRNOS"]

_SHA = re.compile(r"^[0-9a-f]{64}$")
CHUNK = 1024 * 1024


class TooLarge(Exception):
    """The content exceeded the size limit (bytes); nothing was stored."""

    def __init__(self, limit: int):
        self.limit = limit
        super().__init__(f"larger than {limit} bytes")


#: errno values that mean "no room to write" (disk full, quota, file-size limit): the
#: server's condition, never the client's fault
DISK_FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG})


def disk_full(exc: BaseException | None) -> OSError | None:
    """The disk-full :class:`OSError` behind ``exc`` (itself, or in its cause/context
    chain, e.g. a library's ``InputError`` raised while handling one), or None."""
    seen = 0
    while exc is not None and seen < 16:
        if isinstance(exc, OSError) and exc.errno in DISK_FULL_ERRNOS:
            return exc
        exc = exc.__cause__ or exc.__context__
        seen += 1
    return None


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class BlobStore:
    """Blobs by sha256 (hex) under ``root``.

    Parameters
    ----------
    root : Path
        Store directory (created if missing).
    """

    def __init__(self, root: Path):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)

    def path(self, sha256: str) -> Path:
        """Where blob ``sha256`` lives (whether or not it exists)."""
        if not _SHA.match(sha256):
            raise ValueError(f"not a sha256 hex digest: {sha256!r}")
        return self.root / sha256[:2] / sha256

    def exists(self, sha256: str) -> bool:
        """True if the blob is stored."""
        return self.path(sha256).is_file()

    def open(self, sha256: str) -> BinaryIO:
        """Open a stored blob for reading (binary)."""
        return self.path(sha256).open("rb")

    def read(self, sha256: str) -> bytes:
        """A stored blob's bytes (use for small blobs only)."""
        return self.path(sha256).read_bytes()

    def new_temp(self) -> tuple[int, Path]:
        """A fresh temporary file in the store (fd, path), for :meth:`commit_temp`."""
        fd, name = tempfile.mkstemp(prefix=".tmp-", dir=self.root)
        return fd, Path(name)

    def commit_temp(self, tmp: Path, sha256: str) -> Path:
        """fsync ``tmp`` (already fully written) and rename it to blob ``sha256``.

        If the blob already exists the temp file is removed instead (same content).
        """
        final = self.path(sha256)
        if final.is_file():
            tmp.unlink(missing_ok=True)
            return final
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        final.parent.mkdir(exist_ok=True)
        os.replace(tmp, final)
        _fsync_dir(final.parent)
        return final

    def put_bytes(self, data: bytes) -> str:
        """Store ``data``; returns its sha256 (hex)."""
        sha = hashlib.sha256(data).hexdigest()
        if self.exists(sha):
            return sha
        fd, tmp = self.new_temp()
        try:
            with os.fdopen(fd, "wb") as fh:
                fh.write(data)
            self.commit_temp(tmp, sha)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        return sha

    def put_file(self, src: Path, max_bytes: int | None = None) -> tuple[str, int]:
        """Copy file ``src`` into the store; returns (sha256, size in bytes)."""
        fd, tmp = self.new_temp()
        digest = hashlib.sha256()
        size = 0
        try:
            with os.fdopen(fd, "wb") as out, open(src, "rb") as fh:
                while chunk := fh.read(CHUNK):
                    size += len(chunk)
                    if max_bytes is not None and size > max_bytes:
                        raise TooLarge(max_bytes)
                    digest.update(chunk)
                    out.write(chunk)
            sha = digest.hexdigest()
            self.commit_temp(tmp, sha)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        return sha, size

    def delete(self, sha256: str) -> None:
        """Remove a blob if present."""
        self.path(sha256).unlink(missing_ok=True)

    def verify(self, sha256: str) -> bool:
        """True if the stored blob's content hashes to its name."""
        digest = hashlib.sha256()
        with self.open(sha256) as fh:
            while chunk := fh.read(CHUNK):
                digest.update(chunk)
        return digest.hexdigest() == sha256

    def clean_temp(self, older_than_s: float = 0.0) -> int:
        """Remove leftover temporary files (from a crash); returns how many. A store that
        other instances write to at the same time keeps files younger than
        ``older_than_s`` (s): they may be uploads in progress there."""
        import time

        n, cutoff = 0, time.time() - older_than_s
        for tmp in self.root.glob(".tmp-*"):
            try:
                if older_than_s and tmp.stat().st_mtime > cutoff:
                    continue
            except FileNotFoundError:
                continue
            tmp.unlink(missing_ok=True)
            n += 1
        return n

    def names(self) -> list[str]:
        """Every stored blob's sha256."""
        return sorted(p.name for p in self.root.glob("??/*") if _SHA.match(p.name))


class Blobs(Protocol):
    """What the service needs of a blob store (every instance and worker must see the same
    blobs: docs/deploy.md says what a shared filesystem or an S3-compatible store needs).

    :class:`BlobStore` (a local or shared directory) is the one implementation today.
    """

    def exists(self, sha256: str) -> bool: ...
    def open(self, sha256: str) -> BinaryIO: ...
    def read(self, sha256: str) -> bytes: ...
    def put_bytes(self, data: bytes) -> str: ...
    def put_file(self, src: Path, max_bytes: int | None = None) -> tuple[str, int]: ...
    def delete(self, sha256: str) -> None: ...
    def verify(self, sha256: str) -> bool: ...
    def names(self) -> list[str]: ...


def open_blob_store(settings) -> BlobStore:
    """The blob store of ``settings`` (:class:`service.settings.Settings`): the directory
    ``settings.blob_dir``, which several instances share when it is on a shared filesystem."""
    return BlobStore(settings.blob_dir)
