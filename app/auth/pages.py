"""The small HTML pages a person reaches from a link outside the web UI."""

from __future__ import annotations

import html

from fastapi.responses import HTMLResponse

_REFUSED = {
    "used": (
        "This sign-in link has already been used or replaced",
        "Each sign-in link works once, and a newer link or a password change makes older "
        "ones stop working. If you set a password, sign in with it; otherwise ask an "
        "administrator of your project for a new link.",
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
    "welcome": (
        "You already have an account here",
        "You have been added to a project: sign in with your password and it is in your "
        "list of projects. If you never set a password, ask a site administrator for a "
        "sign-in link.",
    ),
    "unknown": (
        "This sign-in link is not valid",
        "Check that the whole link was copied, or ask an administrator for a new one.",
    ),
}
_SIGN_IN_BUTTON = '<p><a class="btn primary" href="/#/login">Go to sign in</a></p>'
_STATUS = {"used": 410, "expired": 410, "inactive": 403, "welcome": 200, "unknown": 404}


def _page(title: str, content: str, status: int) -> HTMLResponse:
    body = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>{html.escape(title)}</title><link rel="icon" href="data:,">
<link rel="stylesheet" href="/css/app.css"></head>
<body class="signin-page"><main class="signin-wrap"><div class="signin card">
<h1>{html.escape(title)}</h1>{content}
</div></main></body></html>
"""
    return HTMLResponse(body, status_code=status)


def link_refused_page(reason: str) -> HTMLResponse:
    """What a browser shows for a login link that cannot be used, with the way on."""
    title, advice = _REFUSED.get(reason, _REFUSED["unknown"])
    content = f"<p>{html.escape(advice)}</p>{_SIGN_IN_BUTTON}"
    return _page(title, content, _STATUS.get(reason, 404))


def switch_account_page(
    current_email: str, link_email: str, token: str, csrf_token: str
) -> HTMLResponse:
    """Asked when a sign-in link is opened in a browser already signed in: following
    someone else's link must not silently swap the session for their account. The
    form carries the session's CSRF token, so only this page can confirm."""
    current, other = html.escape(current_email), html.escape(link_email)
    content = f"""<p>This browser is signed in as <strong>{current}</strong>. The link you
opened signs in as <strong>{other}</strong>.</p>
<p>Switch only if {other} is your account: whatever you do next would be done as them.
If someone sent you this link unasked, stay signed in as yourself.</p>
<form method="post" action="/api/v1/auth/login-link" class="row">
<input type="hidden" name="token" value="{html.escape(token)}">
<input type="hidden" name="csrf_token" value="{html.escape(csrf_token)}">
<button type="submit" class="btn primary" id="switch-account">Sign in as {other}</button>
<a class="btn ghost" id="stay-signed-in" href="/">Stay signed in as {current}</a>
</form>"""
    return _page("Switch account?", content, 200)


def switch_refused_page() -> HTMLResponse:
    """The confirmation came without this browser's session (another site's form, or
    the session ended meanwhile)."""
    content = (
        "<p>This confirmation did not come from this browser's sign-in page, or your "
        "session ended meanwhile. Nothing changed. Open the sign-in link again to "
        'choose.</p><p><a class="btn primary" href="/">Go to the projects</a></p>'
    )
    return _page("Account not switched", content, 403)
