"""FastAPI dependencies: the service and settings come from the app, so tests can override them.

Every dependency is ``async def`` although none awaits anything: FastAPI runs a plain ``def``
dependency in the threadpool, a thread hop each (two per /segment request for the service
lookup) for a dictionary read.
"""

from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from app.config import Settings
from app.errors import Forbidden, NotReady, Unauthorized
from app.service import LidarSegService


async def get_settings(request: Request) -> Settings:
    """The settings the app was created with."""
    settings: Settings = request.app.state.settings
    return settings


async def get_optional_service(request: Request) -> LidarSegService | None:
    """The started service, or None while the lifespan has not run (yet)."""
    service: LidarSegService | None = getattr(request.app.state, "service", None)
    return service


async def get_service(
    service: Annotated[LidarSegService | None, Depends(get_optional_service)],
) -> LidarSegService:
    """The started service; 503 while the server is still starting."""
    if service is None:
        raise NotReady("the service is still starting; retry in a moment")
    return service


SettingsDep = Annotated[Settings, Depends(get_settings)]
OptionalServiceDep = Annotated[LidarSegService | None, Depends(get_optional_service)]
ServiceDep = Annotated[LidarSegService, Depends(get_service)]


#: Documents the bearer scheme in the OpenAPI schema; the check itself is ``require_admin``'s, so
#: that every refusal is a one-sentence 401/403 (``auto_error=False``: it never answers itself).
bearer_scheme = HTTPBearer(
    auto_error=False, scheme_name="adminToken",
    description="the server's LIDARSEG_ADMIN_TOKEN (admin endpoints answer 403 without one)",
)


async def require_admin(
    request: Request,
    settings: SettingsDep,
    _documented: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer_scheme)],
) -> None:
    """Admin guard: 403 when no token is configured, 401 unless the bearer token matches."""
    if settings.admin_token is None or not settings.admin_token.get_secret_value():
        raise Forbidden("admin endpoints are disabled: set LIDARSEG_ADMIN_TOKEN on the server")
    header = request.headers.get("authorization", "")
    scheme, _, token = header.partition(" ")
    token = token.strip(" \t")
    if scheme.lower() != "bearer" or not token:
        raise Unauthorized("this admin endpoint needs an 'Authorization: Bearer <token>' header")
    expected = settings.admin_token.get_secret_value().encode("utf-8")
    # Starlette decodes header bytes as latin-1, so encoding back gives exactly the bytes the
    # client sent: a non-ASCII token configured on the server matches the same token sent as
    # UTF-8 (str.encode() would turn those bytes into mojibake that never matches).
    given = token.encode("latin-1", errors="replace")
    # Constant-time comparison: the time taken must not reveal how much of the token matched.
    if not hmac.compare_digest(given, expected):
        raise Unauthorized("the bearer token is not valid for this server")


AdminDep = Depends(require_admin)
