"""The small HTML pages a person reaches from a link outside the web UI."""

from __future__ import annotations

import html

from fastapi.responses import HTMLResponse

_REFUSED = {
    "used": (
        "This sign-in link has already been used",
        "Each sign-in link works once. If you set a password, sign in with it; otherwise "
        "ask an administrator of your project for a new link.",
    ),
    "expired": (
        "This sign-in link has expired",
        "Ask an administrator of your project for a new link, or sign in with your "
        "password if you have set one.",
    ),
    "inactive": (
        "This account is deactivated",
        "Ask a site administrator to reactivate it.",
    ),
    "unknown": (
        "This sign-in link is not valid",
        "Check that the whole link was copied, or ask an administrator for a new one.",
    ),
}
_STATUS = {"used": 410, "expired": 410, "inactive": 403, "unknown": 404}


def link_refused_page(reason: str) -> HTMLResponse:
    """What a browser shows for a login link that cannot be used, with the way on."""
    title, advice = _REFUSED.get(reason, _REFUSED["unknown"])
    body = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>{html.escape(title)}</title><link rel="icon" href="data:,">
<link rel="stylesheet" href="/css/app.css"></head>
<body class="signin-page"><main class="signin-wrap"><div class="signin card">
<h1>{html.escape(title)}</h1><p>{html.escape(advice)}</p>
<p><a class="btn primary" href="/#/login">Go to sign in</a></p>
</div></main></body></html>
"""
    return HTMLResponse(body, status_code=_STATUS.get(reason, 404))
