"""Security headers on every response, and forwarded headers from trusted proxies only.

The web UI loads its scripts, styles and images from this origin alone (images also
as blob: and data: URLs made by its own code), so a content security policy can
refuse any other script and any framing by another site; the referrer is withheld so
that no URL (e.g. one carrying a login link's token) leaks to another site.
"""

from __future__ import annotations

from urllib.parse import urlsplit

from fastapi import FastAPI
from starlette.types import ASGIApp, Message, Receive, Scope, Send
from uvicorn.middleware.proxy_headers import ProxyHeadersMiddleware

from app.config import Settings

CONTENT_SECURITY_POLICY = (
    "default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; "
    "img-src 'self' data: blob:; connect-src 'self'; object-src 'none'; "
    "base-uri 'self'; form-action 'self'; frame-ancestors 'none'"
)


def content_security_policy(map_tile_url: str = "") -> str:
    """The policy, with the map tile server's origin allowed as an image source."""
    if not map_tile_url:
        return CONTENT_SECURITY_POLICY
    parts = urlsplit(map_tile_url)
    origin = f"{parts.scheme}://{parts.netloc}"
    return CONTENT_SECURITY_POLICY.replace("img-src 'self'", f"img-src 'self' {origin}")


def security_headers(map_tile_url: str = "") -> list[tuple[bytes, bytes]]:
    return [
        (b"content-security-policy", content_security_policy(map_tile_url).encode()),
        (b"x-frame-options", b"DENY"),
        (b"referrer-policy", b"no-referrer"),
        (b"x-content-type-options", b"nosniff"),
    ]


SECURITY_HEADERS = security_headers()


class SecurityHeadersMiddleware:
    """Pure ASGI (streams stay streamed): adds the security headers unless already set."""

    def __init__(self, app: ASGIApp, headers: list[tuple[bytes, bytes]] = SECURITY_HEADERS) -> None:
        self.app = app
        self.headers = headers

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", []))
                present = {name.lower() for name, _ in headers}
                headers.extend(h for h in self.headers if h[0] not in present)
                message["headers"] = headers
            await send(message)

        await self.app(scope, receive, send_with_headers)


def trusted_proxy_list(settings: Settings) -> list[str]:
    return [part.strip() for part in settings.trusted_proxies.split(",") if part.strip()]


def install_http_middleware(app: FastAPI, settings: Settings) -> None:
    """Security headers on every response; the client address and scheme taken from
    X-Forwarded-For / X-Forwarded-Proto when the peer is a trusted proxy.

    The headers wrap the whole middleware stack, so that the answers made outside the
    app's own middleware get them too (Starlette's 413 for a body past the limit and
    its 500, as the request-id layer rewrites them): install after
    ``app.errors.install_outermost``.
    """
    proxies = trusted_proxy_list(settings)
    if proxies:
        app.add_middleware(ProxyHeadersMiddleware, trusted_hosts=proxies)
    build = app.build_middleware_stack
    headers = security_headers(settings.map_tile_url)

    def build_with_headers() -> ASGIApp:
        return SecurityHeadersMiddleware(build(), headers=headers)

    app.build_middleware_stack = build_with_headers  # type: ignore[method-assign]
