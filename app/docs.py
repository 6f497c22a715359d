"""Swagger UI at ``/docs`` without the internet (a clinic may have none).

FastAPI's default ``/docs`` page loads Swagger UI from a CDN. Here the assets come from the
installed ``swagger-ui-py`` package (Swagger UI 5, which renders the OpenAPI 3.1 documents
FastAPI writes) under ``/vendor/swagger-ui/``, and the page's start-up code is a script file
of this server, so the page runs under a self-only Content-Security-Policy
(:data:`DOCS_CSP`: no inline script, no external host). ReDoc is not offered (it too would
need a CDN).
"""

from __future__ import annotations

import re
from functools import lru_cache
from importlib import resources
from pathlib import Path

from fastapi import FastAPI, HTTPException
from fastapi.responses import FileResponse, HTMLResponse, Response

__all__ = [
    "DOCS_CSP",
    "DOCS_PATHS",
    "SWAGGER_ASSETS",
    "install_offline_docs",
    "swagger_ui_dir",
]

DOCS_PATHS = frozenset({"/docs", "/docs/oauth2-redirect"})
"""The HTML pages of the API docs."""

DOCS_CSP = (
    "default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; "
    "img-src 'self' data:; frame-ancestors 'none'; object-src 'none'; base-uri 'none'; "
    "form-action 'self'"
)
"""Content-Security-Policy of the docs pages: this server only (inline styles: Swagger UI
sets style attributes)."""

SWAGGER_ASSETS = {
    "swagger-ui-bundle.js": "text/javascript",
    "swagger-ui.css": "text/css",
    "favicon-32x32.png": "image/png",
}
"""Files served from the package under ``/vendor/swagger-ui/`` (name → media type)."""

_PAGE = """<!doctype html>
<html lang="en">
<head>
  <meta charset="utf-8">
  <title>{title} — API docs</title>
  <link rel="icon" type="image/png" href="/vendor/swagger-ui/favicon-32x32.png">
  <link rel="stylesheet" href="/vendor/swagger-ui/swagger-ui.css">
</head>
<body>
<div id="swagger-ui"></div>
<script src="/vendor/swagger-ui/swagger-ui-bundle.js"></script>
<script src="/docs/swagger-init.js"></script>
</body>
</html>
"""

_INIT = """"use strict";
window.ui = SwaggerUIBundle({{
  url: {openapi_url!r},
  dom_id: "#swagger-ui",
  layout: "BaseLayout",
  deepLinking: true,
  showExtensions: true,
  showCommonExtensions: true,
  validatorUrl: null,
  oauth2RedirectUrl: window.location.origin + "/docs/oauth2-redirect",
  presets: [SwaggerUIBundle.presets.apis, SwaggerUIBundle.SwaggerUIStandalonePreset],
}});
"""

_REDIRECT_PAGE = """<!doctype html>
<html lang="en-US">
<title>Swagger UI: OAuth2 Redirect</title>
<body><script src="/docs/oauth2-redirect.js"></script></body>
</html>
"""


def swagger_ui_dir() -> Path:
    """Folder of the Swagger UI files in the installed ``swagger-ui-py`` package."""
    return Path(str(resources.files("swagger_ui") / "static"))


@lru_cache(maxsize=1)
def _redirect_js() -> str:
    html = (swagger_ui_dir() / "oauth2-redirect.html").read_text(encoding="utf-8")
    match = re.search(r"<script>(.*?)</script>", html, re.S)
    body = match.group(1) if match else "function run () { window.close(); }"
    return body + "\nwindow.addEventListener('load', run);\n"


def install_offline_docs(app: FastAPI, openapi_url: str) -> None:
    """Add ``/docs`` (+ its script, the OAuth2 redirect) and ``/vendor/swagger-ui/*``.

    Create the app with ``docs_url=None, redoc_url=None`` first.

    Args:
        app: The application.
        openapi_url: Where the OpenAPI document is served.
    """
    page = _PAGE.format(title=app.title)
    init = _INIT.format(openapi_url=openapi_url)

    @app.get("/docs", include_in_schema=False)
    def swagger_page() -> HTMLResponse:
        return HTMLResponse(page)

    @app.get("/docs/swagger-init.js", include_in_schema=False)
    def swagger_init() -> Response:
        return Response(init, media_type="text/javascript")

    @app.get("/docs/oauth2-redirect", include_in_schema=False)
    def swagger_redirect() -> HTMLResponse:
        return HTMLResponse(_REDIRECT_PAGE)

    @app.get("/docs/oauth2-redirect.js", include_in_schema=False)
    def swagger_redirect_js() -> Response:
        return Response(_redirect_js(), media_type="text/javascript")

    @app.get("/vendor/swagger-ui/{name}", include_in_schema=False)
    def swagger_asset(name: str) -> FileResponse:
        media = SWAGGER_ASSETS.get(name)
        if media is None:
            raise HTTPException(status_code=404, detail="not found")
        return FileResponse(swagger_ui_dir() / name, media_type=media)
