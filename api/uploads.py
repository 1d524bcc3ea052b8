"""Multipart job uploads streamed to disk, chunk by chunk, with a size limit: the
bundle never sits in memory, and an oversize one is cut off at the limit (413)."""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from fastapi import HTTPException, Request
from python_multipart.exceptions import FormParserError
from python_multipart.multipart import MultipartParser, parse_options_header

SPEC_FIELD_LIMIT = 1 << 20  # the spec is JSON text; a megabyte is already absurd
FORM_OVERHEAD = 1 << 20  # headers and boundaries around the bundle
SAFE_NAME = re.compile(r"[^A-Za-z0-9._-]+")


class UploadError(HTTPException):
    def __init__(self, code: int, field_name: str, message: str):
        super().__init__(code, message)
        self.field = field_name


@dataclass
class UploadedForm:
    bundle: Path | None = None
    spec_text: str | None = None


def _bundle_filename(filename: str | None) -> str:
    name = SAFE_NAME.sub("_", Path(filename or "").name).lstrip(".")
    suffix = Path(name).suffix.lower()
    if suffix not in (".zip", ".xml"):
        raise UploadError(422, "bundle", f"bundle {filename!r} must be a .zip (the scene .xml at its root) or a bare .xml")
    return name if len(name) <= 128 else f"scene{suffix}"


class _FormReader:
    def __init__(self, folder: Path, limit: int):
        self.folder, self.limit = folder, limit
        self.form = UploadedForm()
        self._header_name = b""
        self._header_value = b""
        self._headers: dict[bytes, bytes] = {}
        self._sink = None
        self._spec = bytearray()
        self._target: str | None = None
        self._bundle_bytes = 0
        self.ended = False  # the closing boundary was read

    def callbacks(self) -> dict:
        return {
            "on_part_begin": self._part_begin,
            "on_header_field": lambda data, start, end: self._add(data[start:end], "_header_name"),
            "on_header_value": lambda data, start, end: self._add(data[start:end], "_header_value"),
            "on_header_end": self._header_end,
            "on_headers_finished": self._headers_finished,
            "on_part_data": self._part_data,
            "on_part_end": self._part_end,
            "on_end": self._end,
        }

    def _add(self, data: bytes, attribute: str) -> None:
        setattr(self, attribute, getattr(self, attribute) + data)

    def _part_begin(self) -> None:
        self._headers, self._target = {}, None

    def _header_end(self) -> None:
        self._headers[self._header_name.strip().lower()] = self._header_value.strip()
        self._header_name = self._header_value = b""

    def _headers_finished(self) -> None:
        _, options = parse_options_header(self._headers.get(b"content-disposition", b""))
        name = options.get(b"name", b"").decode("utf-8", "replace")
        if name == "bundle":
            if self.form.bundle is not None:
                raise UploadError(422, "bundle", "send one bundle per job")
            filename = options.get(b"filename")
            self.form.bundle = self.folder / _bundle_filename(filename.decode("utf-8", "replace") if filename else None)
            self._sink = self.form.bundle.open("xb")
            self._target = "bundle"
        elif name == "spec":
            self._target = "spec"
        else:  # a misspelt field would otherwise be lost without a word
            raise UploadError(422, name or "body", f"unknown form field {name!r}: a job upload has a 'bundle' "
                                                   "and optionally a 'spec'")

    def _part_data(self, data: bytes, start: int, end: int) -> None:
        chunk = data[start:end]
        if self._target == "bundle":
            self._bundle_bytes += len(chunk)
            if self._bundle_bytes > self.limit:
                raise UploadError(413, "bundle", f"bundle is larger than the upload limit of {self.limit} bytes")
            self._sink.write(chunk)
        elif self._target == "spec":
            self._spec += chunk
            if len(self._spec) > SPEC_FIELD_LIMIT:
                raise UploadError(413, "spec", f"spec is larger than {SPEC_FIELD_LIMIT} bytes")

    def _part_end(self) -> None:
        if self._target == "bundle":
            self._sink.close()
            self._sink = None
        elif self._target == "spec":
            try:
                self.form.spec_text = bytes(self._spec).decode("utf-8")
            except UnicodeDecodeError:
                raise UploadError(422, "spec", "spec is not UTF-8 text") from None
        self._target = None

    def _end(self) -> None:
        self.ended = True

    def close(self) -> None:
        if self._sink is not None:
            self._sink.close()


async def read_form(request: Request, folder: Path, limit: int) -> UploadedForm:
    """Parse a multipart/form-data body into `folder` (bundle) and memory (spec)."""
    _, options = parse_options_header(request.headers.get("content-type", ""))
    boundary = options.get(b"boundary")
    if not boundary:
        raise UploadError(422, "body", "multipart/form-data without a boundary")
    declared = request.headers.get("content-length")
    if declared and declared.isdigit() and int(declared) > limit + FORM_OVERHEAD:
        raise UploadError(413, "bundle",
                          f"upload of {declared} bytes is over the limit of {limit} bytes")
    reader = _FormReader(folder, limit)
    try:
        parser = MultipartParser(boundary, reader.callbacks())
    except ValueError as error:
        raise UploadError(422, "body", f"bad multipart boundary: {error}") from None
    received = 0
    try:
        async for chunk in request.stream():
            received += len(chunk)
            if received > limit + FORM_OVERHEAD:
                raise UploadError(413, "bundle", f"upload is over the limit of {limit} bytes")
            parser.write(chunk)
        parser.finalize()
        if not reader.ended:  # a body cut short: its last part (the spec, say) would be lost
            raise UploadError(422, "body", "multipart body ends before its closing boundary")
    except FormParserError as error:
        raise UploadError(422, "body", f"malformed multipart body: {error}") from None
    finally:
        reader.close()
    return reader.form
