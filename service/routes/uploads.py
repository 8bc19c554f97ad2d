"""The multipart upload that both upload routes take (a volume: routes/volumes.py, a label map:
routes/segmentations.py): the file in the field 'file', checked before it is read."""

from __future__ import annotations

import contextlib

from fastapi import HTTPException, Request
from starlette.formparsers import MultiPartException, MultiPartParser


@contextlib.asynccontextmanager
async def multipart_upload(request: Request, settings, what: str, *, max_files: int = 1):
    """Yields (form, upload) of a POST that sends `what` ("the volume", "the label map") in the
    multipart field 'file', and closes the form after: 415 unless it is multipart/form-data, 413 for
    a declared length over the body limit or a file over the upload limit (a chunked body past the
    limit is stopped by middleware.BodyLimit), 400 for a form that does not parse, 422 without the
    field."""
    limit, body_limit = settings.max_upload_bytes, settings.max_request_bytes
    if not request.headers.get("content-type", "").startswith("multipart/form-data"):
        raise HTTPException(415, f"upload as multipart/form-data with {what} in the field 'file'")
    length = request.headers.get("content-length")
    if length is not None and length.isdigit() and int(length) > body_limit:
        raise HTTPException(413, f"upload of {length} bytes exceeds the limit of {limit} bytes")
    parser = MultiPartParser(request.headers, request.stream(), max_files=max_files, max_fields=4)
    try:
        form = await parser.parse()
    except MultiPartException as exc:
        raise HTTPException(400, f"malformed multipart upload: {exc.message}") from None
    try:
        upload = form.get("file")
        if upload is None or isinstance(upload, str):
            raise HTTPException(422, f"the multipart field 'file' with {what} is missing")
        if upload.size is not None and upload.size > limit:
            raise HTTPException(413, f"file of {upload.size} bytes exceeds the limit of {limit} bytes")
        yield form, upload
    finally:
        await form.close()


def upload_body(file: str, name: str, **fields: dict) -> dict:
    """The OpenAPI requestBody of such an upload: the field 'file' (`file` describes it), 'name' (the
    display name: `name` says its default) and any further form `fields` (name -> schema)."""
    return {"required": True, "content": {"multipart/form-data": {"schema": {
        "type": "object", "required": ["file"],
        "properties": {"file": {"type": "string", "format": "binary", "description": file}, **fields,
                       "name": {"type": "string", "description": name}}}}}}
