"""Streaming multipart uploads straight to disk, with a size limit.

:func:`receive_multipart` reads the request body chunk by chunk (never whole in memory)
and writes each file part to its own file in a fresh scratch folder of the data directory.
Over the limit it stops reading, removes the folder and raises a 413 problem; a malformed
body is a 4xx problem. The caller owns the returned folder and removes it.
"""

from __future__ import annotations

import re
import secrets
import shutil
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

from fastapi import Request
from python_multipart.exceptions import FormParserError
from python_multipart.multipart import MultipartParser, parse_options_header
from starlette.requests import ClientDisconnect

from lfd_deburr.datasets.bundle import member_problem
from service.problems import Problem

__all__ = ["UploadedPart", "Upload", "receive_multipart", "safe_relative_name"]

MAX_FIELD_BYTES = 1024 * 1024
MAX_PARTS = 64
_NAME_OK = re.compile(r"^[^\x00-\x1f\x7f\\:*?\"<>|]{1,200}$")


@dataclass
class UploadedPart:
    """One file part: its form field, the client's file name, and where it is on disk."""

    field: str
    filename: str
    path: Path
    size: int = 0


@dataclass
class Upload:
    """A parsed upload: text fields, file parts, the scratch folder holding them."""

    folder: Path
    fields: dict[str, str] = field(default_factory=dict)
    files: list[UploadedPart] = field(default_factory=list)
    total: int = 0

    def discard(self) -> None:
        """Remove the scratch folder and everything in it."""
        shutil.rmtree(self.folder, ignore_errors=True)


def safe_relative_name(name: str, field_name: str) -> str:
    """A client-given file name as a safe relative POSIX path, or a 422 problem."""
    if not name or not _NAME_OK.match(name):
        raise Problem(422, f"bad file name {name!r}", field_name)
    parts = PurePosixPath(name).parts
    # the path rules of zip members (absolute, '..', backslash), and no '.' parts
    if member_problem(name) or "." in parts or not parts:
        raise Problem(
            422, f"refused file name {name!r}: absolute or escapes the folder", field_name
        )
    return str(PurePosixPath(*parts))


class _Parser:
    def __init__(self, upload: Upload, max_bytes: int):
        self.upload = upload
        self.max_bytes = max_bytes
        self.header_name = b""
        self.header_value = b""
        self.disposition = b""
        self.fh = None
        self.part: UploadedPart | None = None
        self.text: bytearray | None = None
        self.name = ""
        self.count = 0

    def on_part_begin(self):
        self.disposition = b""
        self.part = None
        self.text = None

    def on_header_field(self, data, start, end):
        self.header_name += data[start:end]

    def on_header_value(self, data, start, end):
        self.header_value += data[start:end]

    def on_header_end(self):
        if self.header_name.lower() == b"content-disposition":
            self.disposition = self.header_value
        self.header_name = b""
        self.header_value = b""

    def on_headers_finished(self):
        self.count += 1
        if self.count > MAX_PARTS:
            raise Problem(422, f"more than {MAX_PARTS} parts", "body")
        _, options = parse_options_header(self.disposition)
        if b"name" not in options:
            raise Problem(422, "a multipart part has no Content-Disposition name", "body")
        self.name = options[b"name"].decode("utf-8", "replace")
        if b"filename" in options:
            filename = options[b"filename"].decode("utf-8", "replace")
            path = self.upload.folder / f"part-{self.count:03d}"
            self.part = UploadedPart(self.name, filename, path)
            self.fh = open(path, "xb")
        else:
            self.text = bytearray()

    def on_part_data(self, data, start, end):
        if self.fh is not None:
            self.fh.write(data[start:end])
            self.part.size += end - start
        elif self.text is not None:
            if len(self.text) + end - start > MAX_FIELD_BYTES:
                raise Problem(
                    413,
                    f"form field {self.name!r} is larger than {MAX_FIELD_BYTES} bytes",
                    self.name,
                )
            self.text += data[start:end]

    def on_part_end(self):
        if self.fh is not None:
            self.fh.close()
            self.fh = None
            self.upload.files.append(self.part)
        elif self.text is not None:
            if self.name in self.upload.fields:
                raise Problem(422, f"form field {self.name!r} given twice", self.name)
            try:
                self.upload.fields[self.name] = self.text.decode("utf-8")
            except UnicodeDecodeError:
                raise Problem(
                    422, f"form field {self.name!r} is not UTF-8 text", self.name
                ) from None

    def close(self):
        if self.fh is not None:
            self.fh.close()
            self.fh = None


async def receive_multipart(request: Request, scratch: Path, max_bytes: int) -> Upload:
    """Parse a ``multipart/form-data`` request body into files in a new scratch folder.

    Parameters
    ----------
    request : Request
        The incoming request.
    scratch : Path
        Parent of the scratch folder (on the same filesystem as the blob store).
    max_bytes : int
        Largest accepted body (bytes): over it, 413 and nothing kept.

    Returns
    -------
    Upload
    """
    ctype = request.headers.get("content-type", "")
    kind, params = parse_options_header(ctype)
    if kind != b"multipart/form-data" or b"boundary" not in params:
        raise Problem(415, "the body must be multipart/form-data with a boundary", "Content-Type")
    length = request.headers.get("content-length")
    if length is not None:
        try:
            declared = int(length)
        except ValueError:
            raise Problem(400, "Content-Length is not a number", "Content-Length") from None
        if declared > max_bytes:
            raise Problem(
                413,
                f"upload of {declared} bytes is over the limit of {max_bytes} bytes",
                "body",
                limit_bytes=max_bytes,
            )
    scratch.mkdir(parents=True, exist_ok=True)
    folder = scratch / f"upload-{secrets.token_hex(8)}"
    folder.mkdir()
    upload = Upload(folder)
    state = _Parser(upload, max_bytes)
    callbacks = {
        name: getattr(state, name)
        for name in (
            "on_part_begin",
            "on_part_data",
            "on_part_end",
            "on_header_field",
            "on_header_value",
            "on_header_end",
            "on_headers_finished",
        )
    }
    try:
        parser = MultipartParser(params[b"boundary"], callbacks)
        async for chunk in request.stream():
            upload.total += len(chunk)
            if upload.total > max_bytes:
                raise Problem(
                    413,
                    f"upload is over the limit of {max_bytes} bytes",
                    "body",
                    limit_bytes=max_bytes,
                )
            parser.write(chunk)
        parser.finalize()
    except FormParserError as exc:
        state.close()
        upload.discard()
        raise Problem(422, f"malformed multipart body: {exc}", "body") from None
    except ClientDisconnect:
        state.close()
        upload.discard()  # nothing kept; nobody reads this answer, but it is not an error of ours
        raise Problem(
            400, "the client closed the connection before the body ended", "body"
        ) from None
    except BaseException:
        state.close()
        upload.discard()
        raise
    state.close()
    return upload
