"""``HEAD`` on every ``GET`` endpoint (RFC 9110 §9.3.2), answered by the ``GET`` route.

FastAPI routes declared with ``@router.get`` serve ``GET`` only, so ``HEAD /healthz`` (what
``curl -I``, uptime checkers and some load balancers send) was a 405. Declaring ``HEAD`` on each
route would double every operation in the OpenAPI schema; instead the request runs as a ``GET``
and its body is dropped here. The headers, ``Content-Length`` included, are the ``GET``'s.
"""

from __future__ import annotations

from starlette.types import ASGIApp, Message, Receive, Scope, Send


class HeadAsGetMiddleware:
    """Runs a ``HEAD`` request as ``GET`` and sends the answer's headers without its body.

    A route that serves no ``GET`` answers the ``GET`` with its own 405, whose ``Allow`` lists
    what the path takes (``app.api.errors.allowed_methods`` adds ``HEAD`` beside ``GET``).
    The scope is copied, so the middlewares outside this one still see ``HEAD``.
    """

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] != "HEAD":
            await self.app(scope, receive, send)
            return

        async def headers_only(message: Message) -> None:
            if message["type"] == "http.response.body":
                message = {**message, "body": b""}
            await send(message)

        await self.app({**scope, "method": "GET"}, receive, headers_only)
