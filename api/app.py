"""The FastAPI app factory: the REST API under /api/v1 (OpenAPI at /docs), the root
/healthz for container health checks, and the dashboard's router when it is there.

While it runs, the app also rebuilds, every RECONCILE_EVERY_S, any unfinished job of
the store that Redis knows nothing of (Redis lost its data): the store is the truth.
"""
from __future__ import annotations

import logging
import threading
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from api.live import LiveStatus
from api.routes import jobs, system
from api.routes.jobs import API_PREFIX, SpecInvalid
from api.uploads import UploadError
from services.pipeline.jobs import JobError, store_root
from workers import scheduler
from workers.celery_app import BROKER_ERRORS

log = logging.getLogger("pathfarm.api")
RECONCILE_EVERY_S = 15.0


def _error(code: int, errors: list[tuple[str, str]], headers: dict | None = None) -> JSONResponse:
    detail = "; ".join(f"{field}: {message}" if field else message for field, message in errors)
    body = {"detail": detail, "errors": [{"field": field, "message": message} for field, message in errors]}
    return JSONResponse(body, status_code=code, headers=headers)


def _install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(RequestValidationError)
    async def request_invalid(request: Request, exc: RequestValidationError):
        errors = []
        for item in exc.errors():
            location = [str(part) for part in item.get("loc", ())]
            if location and location[0] in ("path", "query", "body", "header", "cookie"):
                location = location[1:] or location
            errors.append((".".join(location), item.get("msg", "invalid")))
        return _error(422, errors)

    @app.exception_handler(SpecInvalid)
    async def spec_invalid(request: Request, exc: SpecInvalid):
        return _error(422, exc.errors)

    @app.exception_handler(JobError)
    async def job_invalid(request: Request, exc: JobError):
        return _error(422, [(exc.field, str(exc))])

    @app.exception_handler(UploadError)
    async def upload_invalid(request: Request, exc: UploadError):
        return _error(exc.status_code, [(exc.field, exc.detail)])

    # Starlette's own, which FastAPI's subclasses: so routing's 404 and 405 have the same body
    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException):
        return _error(exc.status_code, [("", str(exc.detail))], headers=getattr(exc, "headers", None))

    async def redis_down(request: Request, exc: Exception):
        return _error(503, [("redis", f"the farm's Redis is unavailable: {exc}")], headers={"Retry-After": "5"})

    for error_class in BROKER_ERRORS:
        app.add_exception_handler(error_class, redis_down)


def _reconcile_forever(stop: threading.Event) -> None:
    """Every RECONCILE_EVERY_S until `stop`; a round that fails is logged and the next
    one tried: the thread is the farm's only recovery of jobs Redis lost."""
    while not stop.wait(RECONCILE_EVERY_S):
        try:
            scheduler.reconcile_all()
        except BROKER_ERRORS as error:
            log.warning("cannot rebuild jobs now: %s", error)
        except Exception:
            log.exception("rebuilding jobs failed; trying again in %.0f s", RECONCILE_EVERY_S)


def _include_dashboard(app: FastAPI) -> None:
    try:
        from api.dashboard.routes import router as dashboard_router
    except ModuleNotFoundError as error:
        if error.name in ("api.dashboard", "api.dashboard.routes"):
            return  # the dashboard is optional; the API works without it
        raise
    app.include_router(dashboard_router)


def create_app(*, reconcile: bool = True) -> FastAPI:
    @asynccontextmanager
    async def lifespan(app: FastAPI):
        store_root().mkdir(parents=True, exist_ok=True)
        app.state.live = LiveStatus()
        stop = threading.Event()
        if reconcile:
            threading.Thread(target=_reconcile_forever, args=(stop,), name="pathfarm-reconcile", daemon=True).start()
        yield
        stop.set()
        await app.state.live.close()

    app = FastAPI(title="pathfarm", version="0.1.0", lifespan=lifespan, docs_url="/docs",
                  openapi_url=f"{API_PREFIX}/openapi.json",
                  description="A render farm for animations: submit a Mitsuba 3 scene, follow its frames through "
                              "render, flow, filter and finalize, download the results.")
    _install_error_handlers(app)
    app.include_router(jobs.router, prefix=API_PREFIX)
    app.include_router(system.router, prefix=API_PREFIX)
    app.add_api_route("/healthz", system.healthz, include_in_schema=False)
    app.add_api_route("/metrics", system.metrics, include_in_schema=False)
    _include_dashboard(app)
    return app
