"""The API's interactive documentation at ``/api/docs``, served from the Swagger UI files
installed with the service.

Nothing comes from a CDN: the machine may be offline, and the content security policy
allows scripts from this origin only, so the page starts Swagger UI from a script file
of its own rather than an inline one.
"""

from __future__ import annotations

import json

from fastapi import FastAPI
from fastapi.responses import HTMLResponse, Response
from fastapi.staticfiles import StaticFiles
from swagger_ui_bundle import swagger_ui_path

DOCS_URL = "/api/docs"
ASSETS_URL = f"{DOCS_URL}/assets"

_PAGE = """<!doctype html>
<html lang="en">
<head>
  <meta charset="utf-8">
  <meta name="viewport" content="width=device-width, initial-scale=1">
  <title>{title}: REST API</title>
  <link rel="stylesheet" href="{assets}/swagger-ui.css">
  <link rel="icon" type="image/png" href="{assets}/favicon-32x32.png">
</head>
<body>
  <div id="swagger-ui"><p>Loading the API documentation&hellip;</p></div>
  <script src="{assets}/swagger-ui-bundle.js"></script>
  <script src="{docs}/start.js"></script>
</body>
</html>
"""

# validatorUrl null: Swagger UI would otherwise send the schema to an online validator.
_START = """window.ui = SwaggerUIBundle({{
  url: {openapi},
  dom_id: "#swagger-ui",
  deepLinking: true,
  validatorUrl: null,
  presets: [SwaggerUIBundle.presets.apis],
  layout: "BaseLayout",
}});
"""


def install_api_docs(app: FastAPI, openapi_url: str) -> None:
    """Serve the docs page, its start script and Swagger UI's files."""
    page = _PAGE.format(title=app.title, assets=ASSETS_URL, docs=DOCS_URL)
    start = _START.format(openapi=json.dumps(openapi_url))

    @app.get(DOCS_URL, include_in_schema=False)
    def api_docs() -> HTMLResponse:
        return HTMLResponse(page)

    @app.get(f"{DOCS_URL}/start.js", include_in_schema=False)
    def api_docs_start() -> Response:
        return Response(start, media_type="text/javascript")

    app.mount(ASSETS_URL, StaticFiles(directory=swagger_ui_path), name="api-docs-assets")
