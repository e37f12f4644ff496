"""``/console``: the fleet console, server-rendered pages over the ``/v1`` API (issue 34).

The pages hold no fleet data: their script (``server/console/static/console.js``) asks the ``/v1``
endpoints with the API key the user entered, so every scope is enforced exactly as for the API, and a
page without a key shows nothing private. The HTML and its static files go out with a strict
Content-Security-Policy (own scripts and styles only, no inline code, no framing).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, FastAPI, Request
from fastapi import Path as PathParam
from fastapi.responses import HTMLResponse, Response
from fastapi.staticfiles import StaticFiles
from fastapi.templating import Jinja2Templates
from starlette.types import Scope

from vertiakd.config import VEHICLE_ID_PATTERN

CONSOLE = Path(__file__).resolve().parent.parent / "console"
PREFIX = "/console"
SECURITY_HEADERS = {
    "Content-Security-Policy": "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self'; "
    "connect-src 'self'; base-uri 'none'; form-action 'self'; frame-ancestors 'none'",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "X-Frame-Options": "DENY",
}
PRIOR_ID_PATTERN = r"^[0-9a-f]{1,64}$"  # request ids are uuid4 hex

router = APIRouter(prefix=PREFIX, include_in_schema=False, default_response_class=HTMLResponse)
templates = Jinja2Templates(directory=CONSOLE / "templates")


class ConsoleStatic(StaticFiles):
    """The console's script and stylesheet, with the pages' security headers."""

    async def get_response(self, path: str, scope: Scope) -> Response:
        response = await super().get_response(path, scope)
        response.headers.update(SECURITY_HEADERS)
        return response


def _page(request: Request, template: str, title: str, page: str, item: str | None = None) -> Response:
    context: dict[str, Any] = {"title": title, "page": page, "item": item}
    response = templates.TemplateResponse(request, template, context)
    response.headers.update(SECURITY_HEADERS)
    return response


# The pages that need no id: path -> (page, title); each renders ``<page>.html``.
LIST_PAGES = {
    "": ("fleet", "Fleet"),
    "/descriptors": ("descriptors", "Descriptors"),
    "/priors": ("priors", "Prior requests"),
    "/libraries": ("libraries", "Libraries"),
}


def _list_page(page: str, title: str) -> Callable[[Request], Response]:
    def render(request: Request) -> Response:
        return _page(request, f"{page}.html", title, page)

    return render


for _path, (_name, _title) in LIST_PAGES.items():
    router.add_api_route(_path, _list_page(_name, _title), methods=["GET"], name=f"console_{_name}")


@router.get("/vehicles/{vehicle_id}")
def vehicle(request: Request, vehicle_id: Annotated[str, PathParam(pattern=VEHICLE_ID_PATTERN)]) -> Response:
    return _page(request, "vehicle.html", "Vehicle", "vehicle", vehicle_id)


@router.get("/priors/{request_id}")
def prior(request: Request, request_id: Annotated[str, PathParam(pattern=PRIOR_ID_PATTERN)]) -> Response:
    return _page(request, "prior.html", "Prior", "prior", request_id)


def install(app: FastAPI) -> None:
    """The pages and, at ``/console/static``, their script and stylesheet."""
    app.include_router(router)
    app.mount(f"{PREFIX}/static", ConsoleStatic(directory=CONSOLE / "static"), name="console-static")
