"""The service's description of itself: the route table, the OpenAPI document as the
service answers, and 405s with an `Allow` header that names every method of a path.

FastAPI's generated document is finished here, in one place, so that it says
what the service does (tests/test_openapi.py runs schemathesis with every check
against it):

- every error body is `{"detail": str}` (`Problem`), FastAPI's list-of-errors
  422 schema is not what the service sends;
- each operation lists the error statuses it can answer (401 behind the key,
  404 for an unknown volume, 409/410/413/429/503 of the render path, the
  upload's 400/413/415/422);
- parameters carry what pydantic cannot say from the field list alone: the
  image size allowed by this service's settings, the preset names, the inline
  transfer function's shape.
"""

from __future__ import annotations

import re

from fastapi import FastAPI
from starlette.responses import JSONResponse

# No key (README): the probes, the viewer page and its files, and where a browser signs in.
PUBLIC_PATHS = frozenset({"/healthz", "/readyz", "/", "/static/{name}", "/session"})
PROBLEM = {"type": "object", "required": ["detail"], "additionalProperties": False,
           "properties": {"detail": {"type": "string", "description": "what was wrong (never patient data)"}}}
_RETRY = {"Retry-After": {"description": "seconds to wait before retrying", "schema": {"type": "string"}}}

# (method, path regex) -> {status: description}; every match adds its statuses.
ERRORS: list[tuple[str, str, dict[int, str]]] = [
    ("*", r"\{volume_id\}", {404: "unknown volume (GET /volumes lists them)"}),
    ("*", r"/render$|/stream$", {409: "superseded by a newer request of the same session (latest wins)",
                                 410: "the volume was deleted while this frame waited",
                                 503: "render queue full (Retry-After), the volume is still being fetched, or "
                                      "the renderer is unavailable"}),
    ("GET", r"/stream$", {429: "too many streams open (VOXLIGHT_MAX_STREAMS, _PER_CLIENT); Retry-After"}),
    ("POST", r"", {400: "the body cannot be parsed (not UTF-8 JSON, or malformed multipart)",
                   413: "request body over its limit (VOXLIGHT_MAX_BODY_BYTES; an upload's "
                        "VOXLIGHT_MAX_UPLOAD_BYTES)"}),
    ("POST", r"^/volumes$", {400: "the file is not a readable volume, or the multipart body is malformed",
                             413: "the file, its unpacked size, its voxels or its reading time is over a limit",
                             415: "not multipart/form-data, or a file type that is not accepted",
                             422: "the field 'file' is missing, or the Idempotency-Key was used for another file",
                             503: "a volume with this id is being replaced; retry",
                             507: "the service's data directory is full; nothing was stored"}),
    ("POST", r"/segmentations$", {400: "the file is not a readable label map, or the multipart body is malformed",
                                  413: "the file, its voxels or its reading time is over a limit",
                                  415: "not multipart/form-data, or a file type that is not accepted",
                                  422: "the field 'file' is missing, the label map is not on the volume's grid "
                                       "(`detail` says what differs) or holds no whole-number labels, or the "
                                       "label table cannot be read",
                                  507: "the service's data directory is full; nothing was stored"}),
    ("*", r"/render$|/stream$", {404: "unknown volume, or a `segmentation` the volume does not have"}),
    ("DELETE", r"^/volumes/\{volume_id\}$", {409: "the demo volume cannot be deleted"}),
    ("GET", r"^/presets/\{name\}$", {404: "unknown preset"}),
    ("GET", r"^/readyz$", {503: "not ready yet (starting) or the renderer is unavailable"}),
]


def route_table(app: FastAPI) -> list[tuple[str, frozenset[str] | None]]:
    """Every route the app answers: (path template, HTTP methods; None for a WebSocket).

    FastAPI from 0.16x keeps included routers unflattened in `app.routes`;
    `iter_route_contexts` walks them (older versions list the routes themselves)."""
    from fastapi import routing
    from starlette.routing import WebSocketRoute

    walk = getattr(routing, "iter_route_contexts", None)
    out = []
    for r in (walk(app.routes) if walk else app.routes):
        route = getattr(r, "original_route", r)
        path = r.path
        if path is None:
            continue
        out.append((path, None if isinstance(route, WebSocketRoute) else frozenset(r.methods or ())))
    return out


def install(app: FastAPI, settings) -> None:
    """Replace app.openapi with the finished document (built once)."""
    base = app.openapi

    def openapi() -> dict:
        if app.openapi_schema is None:
            sources = list(app.state.voxlight.dicomweb.sources)
            app.openapi_schema = finish(base(), settings, sources)
        return app.openapi_schema

    app.openapi = openapi


def finish(doc: dict, settings, sources: list[str] = ()) -> dict:
    """`sources`: the configured DICOMweb sources (without any, their routes only answer 404
    and are left out of the document)."""
    from .. import transfer

    if not sources:
        for path in [p for p in doc.get("paths", {}) if p.startswith("/dicomweb/{source}")]:
            del doc["paths"][path]

    schemas = doc.setdefault("components", {}).setdefault("schemas", {})
    schemas.pop("HTTPValidationError", None)
    schemas.pop("ValidationError", None)
    schemas["Problem"] = PROBLEM
    problem = {"application/json": {"schema": {"$ref": "#/components/schemas/Problem"}}}
    if settings.api_key:
        doc["components"]["securitySchemes"] = {"bearer": {"type": "http", "scheme": "bearer"},
                                                "api_key": {"type": "apiKey", "in": "query", "name": "api_key"}}
    for path, ops in doc.get("paths", {}).items():
        for method, op in ops.items():
            responses = op.setdefault("responses", {})
            wanted: dict[int, str] = {}
            if op.get("parameters") or op.get("requestBody"):
                wanted[422] = "a parameter or the body is invalid: `detail` names it"
            if path not in PUBLIC_PATHS:
                wanted[401] = "missing or wrong API key (when the service has one)"
                if settings.api_key:
                    op["security"] = [{"bearer": []}, {"api_key": []}]
            for m, pattern, statuses in ERRORS:
                if m in ("*", method.upper()) and re.search(pattern, path):
                    wanted.update(statuses)
            for status, text in wanted.items():
                entry = responses.setdefault(str(status), {"description": text})
                entry.setdefault("description", text)
                if status == 503 or status == 429:
                    entry.setdefault("headers", _RETRY)
            for status, entry in responses.items():
                if status[0] in "45" and not (path == "/readyz" and status == "503"):
                    entry["content"] = problem
            for param in op.get("parameters", []):
                _finish_param(param.get("name"), param.setdefault("schema", {}), settings, transfer, sources)
            body = op.get("requestBody", {}).get("content", {}).get("multipart/form-data", {}).get("schema")
            if body is not None:
                body["additionalProperties"] = False
    for name in ("RenderBody", "ViewerMessage"):
        for field, schema in schemas.get(name, {}).get("properties", {}).items():
            _finish_param(field, schema, settings, transfer, sources)
    return doc


def _finish_param(name: str | None, schema: dict, settings, transfer, sources) -> None:
    if name == "volume_id":
        schema.setdefault("examples", ["demo"])
    elif name == "source" and sources:
        schema["enum"] = sources
    elif name in ("width", "height"):  # this service's limit, or a smaller one of the operation's (turntables)
        schema["maximum"] = min(schema.get("maximum", settings.max_image_size), settings.max_image_size)
    elif name == "preset":
        schema["anyOf"] = [{"type": "string", "enum": transfer.preset_names()}, {"type": "null"}]
    elif name == "tf":
        schema["anyOf"] = [transfer.json_schema(), {"type": "null"}]


class MethodNotAllowed:
    """405 with `Allow` naming every method the path has, over all its routes (Starlette's
    router names only the first route's: OPTIONS /volumes/{id} said `Allow: GET`, not DELETE).
    CORS preflights are answered before this by CORSMiddleware when origins are configured."""

    def __init__(self, app, routes) -> None:
        self.app = app
        self._routes = routes  # callable -> route_table(...)
        self._compiled: list[tuple[re.Pattern, frozenset[str]]] | None = None

    def _methods(self, path: str) -> set[str] | None:
        if self._compiled is None:
            self._compiled = [(re.compile("^" + re.sub(r"\{[^/}]+\}", "[^/]+", t) + "$"), m)
                              for t, m in self._routes() if m is not None]
        found = [m for rx, m in self._compiled if rx.match(path)]
        return set().union(*found) if found else None

    async def __call__(self, scope, receive, send):
        if scope["type"] == "http":
            allowed = self._methods(scope["path"])
            if allowed is not None and "GET" in allowed:
                allowed.add("HEAD")
            if allowed is not None and scope["method"] not in allowed:
                response = JSONResponse({"detail": f"method {scope['method']} is not allowed here"},
                                        status_code=405, headers={"Allow": ", ".join(sorted(allowed))})
                return await response(scope, receive, send)
        return await self.app(scope, receive, send)
