"""ASGI middleware for running behind the router in deploy/ (plain ASGI rather
than Starlette's BaseHTTPMiddleware, so streamed frames pass untouched).

`ReplicaHeader`: X-Voxlight-Replica on every answer, the WebSocket handshake
included: operators see where a volume's caches live, and the cluster test
checks affinity and failover with it.

`BodyLimit`: a request body larger than its limit (`limit_for(scope)`: an
upload's for multipart bodies, VOXLIGHT_MAX_BODY_BYTES for the rest) is
answered 413 before any of it is read when its Content-Length says so, and as
soon as the bytes that arrive pass the limit otherwise: the count is of what
the socket delivers, whatever the headers claim (`Content-Length: 0` with
`Transfer-Encoding: chunked` is a chunked body of any size); nothing past the
limit is ever read or buffered.

It also drains: an answer given before the request body was read (415, 413)
made the server close the connection with unread bytes; the kernel then
resets it, and nginx, still sending the body (uploads stream through it), got
the reset instead of the answer: the client saw a 502 and nginx took the
replica out of the ring.  So the rest of a body within its limit is read
first (the router refuses larger ones itself).  Not for a caller without the
key (401): a body of more than UNAUTHENTICATED_DRAIN_BYTES, or of unknown
size, is left unread and the connection closed, so nobody without the key
can make a replica read a gigabyte.
"""

from __future__ import annotations

from starlette.exceptions import HTTPException

REPLICA_HEADER = "X-Voxlight-Replica"
UNAUTHENTICATED_DRAIN_BYTES = 65536


class ReplicaHeader:
    def __init__(self, app, replica: str) -> None:
        self.app = app
        self.header = (REPLICA_HEADER.lower().encode(), replica.encode())

    async def __call__(self, scope, receive, send):
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)

        async def send_with_header(message):
            if message["type"] in ("http.response.start", "websocket.accept"):
                message = {**message, "headers": [*message.get("headers", ()), self.header]}
            await send(message)

        await self.app(scope, receive, send_with_header)


class BodyTooLarge(HTTPException):
    """Raised by BodyLimit's receive when a chunked body passes its limit (the app's
    HTTPException handler answers it, wherever the body was being read)."""

    def __init__(self, what: str) -> None:
        super().__init__(413, what)


class BodyLimit:
    """`limit_for(scope)` -> (bytes, the limit as the 413 states it)."""

    def __init__(self, app, limit_for) -> None:
        self.app = app
        self.limit_for = limit_for

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        size, (limit, shown) = _body_size(scope), self.limit_for(scope)
        if size > limit:
            return await _too_large(send, f"request body of {size} bytes exceeds {shown}")  # refused unread
        state = {"done": False, "seen": 0, "started": False}

        async def limited_receive():
            message = await receive()
            if message["type"] == "http.request":
                state["seen"] += len(message.get("body", b""))
                state["done"] = not message.get("more_body", False)
                if state["seen"] > limit:
                    raise BodyTooLarge(f"request body exceeds {shown}")
            else:  # http.disconnect
                state["done"] = True
            return message

        async def draining_send(message):
            if message["type"] == "http.response.start":
                state["started"] = True
                if message["status"] == 401 and not state["done"] and (
                        size < 0 or size - state["seen"] > UNAUTHENTICATED_DRAIN_BYTES):
                    state["done"] = True  # left unread: the server closes the connection after the answer
                    message = {**message, "headers": [*message.get("headers", ()), (b"connection", b"close")]}
                while not state["done"] and state["seen"] <= limit:
                    try:
                        await limited_receive()
                    except BodyTooLarge:
                        break
            await send(message)

        try:
            await self.app(scope, limited_receive, draining_send)
        except BodyTooLarge as exc:  # raised where no handler answers it
            if state["started"]:
                raise
            await _too_large(send, exc.detail)


async def _too_large(send, detail: str) -> None:
    import json

    body = json.dumps({"detail": detail}).encode()
    await send({"type": "http.response.start", "status": 413,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                            (b"connection", b"close")]})
    await send({"type": "http.response.body", "body": body})


def _body_size(scope) -> int:
    """Content-Length, 0 without a body, -1 when chunked (any Transfer-Encoding wins over a
    Content-Length, as the server's parser frames the body by it)."""
    headers = dict(scope.get("headers", ()))
    if b"transfer-encoding" in headers:
        return -1
    value = headers.get(b"content-length", b"0").strip()
    return int(value) if value.isdigit() and len(value) <= 18 else 0
