"""Unpacking an untrusted ``.zip`` bundle: path traversal, special files, sizes, zip bombs.

:func:`safe_extract_zip` runs three named stages: :func:`open_zip` (a readable zip),
:func:`check_members` (every entry's name, type and declared size, before anything is
written) and :func:`extract_member` (each file, counting the bytes that actually come out,
since a zip bomb can lie in its header). Errors name the bundle and the member:
``"bundle.zip:../x"``.
"""

from __future__ import annotations

import os
import stat
import zipfile
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

from lfd_deburr.errors import InputError

__all__ = [
    "MAX_MEMBER_BYTES",
    "MAX_TOTAL_BYTES",
    "MAX_MEMBERS",
    "MAX_RATIO",
    "RATIO_FLOOR_BYTES",
    "ZipLimits",
    "member_problem",
    "over_ratio",
    "open_zip",
    "check_members",
    "extract_member",
    "safe_extract_zip",
]

#: Default limits of :func:`safe_extract_zip` (bytes, count).
MAX_MEMBER_BYTES = 512 * 1024 * 1024
MAX_TOTAL_BYTES = 1024 * 1024 * 1024
MAX_MEMBERS = 64
#: Largest compression ratio of a zip member (uncompressed / compressed bytes) bigger than
#: :data:`RATIO_FLOOR_BYTES`: numeric data deflates 2-10:1, a zip bomb 1000:1.
MAX_RATIO = 200.0
RATIO_FLOOR_BYTES = 1024 * 1024

_CHUNK = 1 << 20


@dataclass(frozen=True)
class ZipLimits:
    """Limits of one extraction (see :func:`safe_extract_zip`)."""

    max_member_bytes: int = MAX_MEMBER_BYTES
    max_total_bytes: int = MAX_TOTAL_BYTES
    max_members: int = MAX_MEMBERS
    max_ratio: float | None = MAX_RATIO


def member_problem(name: str) -> str | None:
    """What is wrong with a member name (absolute, ``..``, backslash, NUL), or None."""
    if not name:
        return "empty name"
    if "\\" in name:
        return "backslash in the path (use '/')"
    if name.startswith("/") or (len(name) > 1 and name[1] == ":"):
        return "absolute path"
    if any(p == ".." for p in PurePosixPath(name).parts):
        return "path escapes the folder ('..')"
    if "\x00" in name:
        return "NUL in the name"
    return None


def over_ratio(size: int, packed: int, max_ratio: float | None = MAX_RATIO) -> bool:
    """Whether ``size`` bytes from ``packed`` compressed ones is over ``max_ratio``:1
    (members of at most :data:`RATIO_FLOOR_BYTES` are never refused for their ratio)."""
    return max_ratio is not None and size > RATIO_FLOOR_BYTES and size > max_ratio * max(packed, 1)


def _ratio_message(size: int, packed: int, max_ratio: float) -> str:
    return (
        f"refused: {size} bytes from {packed} compressed bytes is a ratio over "
        f"{max_ratio:g}:1 (a zip bomb?); at most {max_ratio:g}:1 per member"
    )


def open_zip(zip_path: Path, label: str) -> zipfile.ZipFile:
    """Stage 1: the zip file, or ``InputError(label)`` if it is missing or unreadable."""
    try:
        return zipfile.ZipFile(zip_path)
    except FileNotFoundError:
        raise InputError(label, "no such file") from None
    except (zipfile.BadZipFile, OSError) as exc:
        raise InputError(label, f"not a readable zip file ({exc})") from None


def _check_member(info: zipfile.ZipInfo, label: str) -> None:
    """One entry: a plain, unencrypted file or folder with a safe name."""
    name = info.filename
    where = f"{label}:{name}"
    problem = member_problem(name)
    if problem:
        raise InputError(where, f"refused: {problem}")
    mode = (info.external_attr >> 16) & 0xFFFF
    if mode and stat.S_ISLNK(mode):
        raise InputError(where, "refused: symbolic link")
    # many writers store permission bits only (no file type): that is a plain file
    if stat.S_IFMT(mode) not in (0, stat.S_IFREG, stat.S_IFDIR):
        raise InputError(where, "refused: not a regular file")
    if info.flag_bits & 0x1:
        raise InputError(where, "refused: encrypted member")


def check_members(infos: list[zipfile.ZipInfo], label: str, limits: ZipLimits) -> None:
    """Stage 2: every entry checked on its header before anything is written.

    Raises
    ------
    InputError
        Too many entries, a bad member (:func:`member_problem`, a link or special file,
        encrypted, over a size or ratio limit), a duplicate name (case-insensitive), or a
        declared total over ``limits.max_total_bytes``.
    """
    if len(infos) > limits.max_members:
        raise InputError(label, f"has {len(infos)} entries, at most {limits.max_members} allowed")
    seen: set[str] = set()
    declared = 0
    for info in infos:
        _check_member(info, label)
        where = f"{label}:{info.filename}"
        key = str(PurePosixPath(info.filename)).rstrip("/").lower()
        if key in seen:
            raise InputError(where, "refused: duplicate member name")
        seen.add(key)
        if info.file_size > limits.max_member_bytes:
            raise InputError(
                where,
                f"refused: {info.file_size} bytes uncompressed, at most "
                f"{limits.max_member_bytes} per member",
            )
        declared += info.file_size
        if declared > limits.max_total_bytes:
            raise InputError(
                label, f"refused: more than {limits.max_total_bytes} bytes uncompressed in total"
            )
        if over_ratio(info.file_size, info.compress_size, limits.max_ratio):
            raise InputError(
                where, _ratio_message(info.file_size, info.compress_size, limits.max_ratio)
            )


def _copy_bounded(src, dst, info, label: str, limits: ZipLimits, total: int) -> int:
    """Copy one member, counting what actually comes out; returns the new running total."""
    size = 0
    where = f"{label}:{info.filename}"
    while chunk := src.read(_CHUNK):
        size += len(chunk)
        total += len(chunk)
        # the declared size may lie: count what actually comes out
        if size > limits.max_member_bytes or size > info.file_size:
            raise InputError(
                where,
                "refused: decompresses to more bytes than declared or "
                f"allowed ({limits.max_member_bytes})",
            )
        if total > limits.max_total_bytes:
            raise InputError(
                label, f"refused: more than {limits.max_total_bytes} bytes uncompressed in total"
            )
        if over_ratio(size, info.compress_size, limits.max_ratio):
            raise InputError(where, _ratio_message(size, info.compress_size, limits.max_ratio))
        dst.write(chunk)
    return total


def extract_member(
    zf: zipfile.ZipFile, info, root: Path, label: str, limits: ZipLimits, total: int
) -> tuple[Path | None, int]:
    """Stage 3: one entry written below ``root`` (resolved); (file or None, running total).

    A member that fails is removed, so nothing is left half-written.
    """
    where = f"{label}:{info.filename}"
    target = (root / info.filename).resolve()
    if target != root and root not in target.parents:
        raise InputError(where, "refused: path escapes the folder")
    if info.is_dir():
        target.mkdir(parents=True, exist_ok=True)
        return None, total
    target.parent.mkdir(parents=True, exist_ok=True)
    try:
        with zf.open(info) as src, open(target, "xb") as dst:
            total = _copy_bounded(src, dst, info, label, limits, total)
    except InputError:
        target.unlink(missing_ok=True)
        raise
    except FileExistsError:
        raise InputError(where, "refused: the destination already has this file") from None
    except (zipfile.BadZipFile, OSError, EOFError, RuntimeError, NotImplementedError) as exc:
        target.unlink(missing_ok=True)
        raise InputError(where, f"cannot extract: {exc}") from None
    return target, total


def safe_extract_zip(
    zip_path: str | os.PathLike,
    dest_dir: str | os.PathLike,
    max_member_bytes: int = MAX_MEMBER_BYTES,
    max_total_bytes: int = MAX_TOTAL_BYTES,
    max_members: int = MAX_MEMBERS,
    max_ratio: float | None = MAX_RATIO,
) -> list[Path]:
    """Extract a zip bundle into ``dest_dir`` without trusting anything in it.

    Refused: absolute paths, ``..`` components, backslashes, symlinks and other special
    files, encrypted members, duplicate names, more than ``max_members`` members, members
    (or a total) larger than the limits, and members over :data:`RATIO_FLOOR_BYTES` that
    inflate more than ``max_ratio`` times their compressed size — checked on the declared
    sizes first and again on the bytes actually decompressed (a zip bomb can lie in its
    header).

    Parameters
    ----------
    zip_path : path-like
        The ``.zip`` file.
    dest_dir : path-like
        Destination folder (created); members land only below it.
    max_member_bytes, max_total_bytes : int
        Largest uncompressed member and total (bytes).
    max_members : int
        Most entries (files and folders).
    max_ratio : float or None
        Largest uncompressed / compressed size of a member bigger than
        :data:`RATIO_FLOOR_BYTES` (None: no ratio limit).

    Returns
    -------
    list of Path
        The extracted files.

    Raises
    ------
    InputError
        Field ``"<zip name>"`` or ``"<zip name>:<member>"``; nothing is left half-written
        (a failed member is removed).
    """
    zip_path = Path(zip_path)
    label = zip_path.name
    limits = ZipLimits(max_member_bytes, max_total_bytes, max_members, max_ratio)
    dest = Path(dest_dir)
    dest.mkdir(parents=True, exist_ok=True)
    root = dest.resolve()
    written: list[Path] = []
    with open_zip(zip_path, label) as zf:
        infos = zf.infolist()
        check_members(infos, label, limits)
        total = 0
        for info in infos:
            target, total = extract_member(zf, info, root, label, limits, total)
            if target is not None:
                written.append(target)
    return written
