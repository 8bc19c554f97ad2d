"""ASGI middleware for running behind the router in deploy/ (plain ASGI rather
than Starlette's BaseHTTPMiddleware, so streamed frames pass untouched).

`ReplicaHeader`: X-Voxlight-Replica on every answer, the WebSocket handshake
included: operators see where a volume's caches live, and the cluster test
checks affinity and failover with it.

`DrainRequestBody`: an answer given before the request body was read (401
without the key, 415, 413) made the server close the connection with unread
bytes; the kernel then resets it, and nginx, still sending the body (uploads
stream through it), got the reset instead of the answer: the client saw a 502
and nginx took the replica out of the ring.  So the rest of the body is read
first, up to the largest body the service accepts (the router refuses larger
ones itself).
"""

from __future__ import annotations

REPLICA_HEADER = "X-Voxlight-Replica"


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


class DrainRequestBody:
    def __init__(self, app, limit: int) -> None:
        self.app = app
        self.limit = limit

    async def __call__(self, scope, receive, send):
        size = _body_size(scope)
        if scope["type"] != "http" or size == 0 or size > self.limit:
            return await self.app(scope, receive, send)  # nothing to drain, or refused unread
        state = {"done": False, "seen": 0}

        async def tracking_receive():
            message = await receive()
            if message["type"] == "http.request":
                state["seen"] += len(message.get("body", b""))
                state["done"] = not message.get("more_body", False)
            else:  # http.disconnect
                state["done"] = True
            return message

        async def draining_send(message):
            if message["type"] == "http.response.start":
                while not state["done"] and state["seen"] <= self.limit:
                    await tracking_receive()
            await send(message)

        await self.app(scope, tracking_receive, draining_send)


def _body_size(scope) -> int:
    """Content-Length, 0 without a body, -1 when chunked (size unknown)."""
    for name, value in scope.get("headers", ()):
        if name == b"content-length":
            return int(value) if value.strip().isdigit() else 0
        if name == b"transfer-encoding":
            return -1
    return 0
