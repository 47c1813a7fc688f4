"""The browser demo page (DESIGN section 4, ``GET /``): ``service/static/index.html``.

Its assets are served under ``/static``. Without the page (a trimmed install) a small
placeholder points at the API docs instead.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, FastAPI
from fastapi.responses import FileResponse, HTMLResponse, Response
from fastapi.staticfiles import StaticFiles

STATIC_DIR = Path(__file__).resolve().parents[1] / "static"

router = APIRouter(tags=["demo"])

_PLACEHOLDER = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>LLMI3D</title></head>
<body><h1>LLMI3D grounding service</h1>
<p>The demo page is not installed. The API is documented at <a href="/docs">/docs</a>.</p>
</body></html>
"""


@router.get("/", include_in_schema=False)
async def index() -> Response:
    page = STATIC_DIR / "index.html"
    if page.is_file():
        return FileResponse(page, media_type="text/html")
    return HTMLResponse(_PLACEHOLDER)


def mount_static(app: FastAPI) -> None:
    """``/static/*`` from ``service/static`` when it exists."""
    if STATIC_DIR.is_dir():
        app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
