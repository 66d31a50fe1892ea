"""``mount_dashboard(app)``: the static web dashboard at ``/`` (docs/design.md §4).

One static page (``dashboard/index.html`` + ``dashboard.js`` + ``dashboard.css``), no build
step and nothing fetched from elsewhere.  The files themselves need no token: the page asks
for the API token, keeps it in ``sessionStorage`` and sends it as ``Authorization: Bearer``
on its calls to ``/api/v1``.  Routes are explicit (not a mount at ``/``), so calling this
before or after the API routers are included shadows nothing.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import FastAPI, HTTPException
from fastapi.responses import FileResponse

DASHBOARD_DIR = Path(__file__).with_name("dashboard")

_TYPES = {
    "index.html": "text/html; charset=utf-8",
    "dashboard.js": "text/javascript; charset=utf-8",
    "dashboard.css": "text/css; charset=utf-8",
}
# same-origin only: the page loads nothing from a CDN and talks only to this coordinator
_HEADERS = {
    "Content-Security-Policy": "default-src 'self'; img-src 'self' data:; "
    "style-src 'self'; script-src 'self'; connect-src 'self'; frame-ancestors 'none'",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "Cache-Control": "no-cache",
}


def _file(name: str) -> FileResponse:
    if name not in _TYPES:
        raise HTTPException(status_code=404, detail=f"no dashboard file {name!r}")
    return FileResponse(DASHBOARD_DIR / name, media_type=_TYPES[name], headers=_HEADERS)


def mount_dashboard(app: FastAPI) -> None:
    """Serve the dashboard: ``/`` (and ``/dashboard/``) the page, ``/dashboard/<file>`` its
    script and style sheet.  No authentication on these static files.  Idempotent."""
    if getattr(app.state, "dashboard_mounted", False):
        return
    app.state.dashboard_mounted = True

    @app.get("/", include_in_schema=False)
    def dashboard_index() -> FileResponse:
        return _file("index.html")

    @app.get("/dashboard/", include_in_schema=False)
    def dashboard_index_alias() -> FileResponse:
        return _file("index.html")

    @app.get("/dashboard/{name}", include_in_schema=False)
    def dashboard_file(name: str) -> FileResponse:
        return _file(name)
