"""The dashboard at `/`: sign-in, the owner's jobs, one job's frames × stages grid (live
over the API's SSE stream), previews noisy vs filtered, the finished animation, the
report, errors and logs, and the workers seen in the last minute.

Pages are server-rendered (Jinja); a little plain JavaScript from this package swaps
in fresh fragments and follows the SSE stream. The browser talks to the REST API
(/api/v1) itself with the HttpOnly cookie that the sign-in form sets, which the API
accepts as it accepts a Bearer token (api/deps.py): the same owner checks everywhere.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import redis
from fastapi import APIRouter, Depends, Form, HTTPException, Request
from fastapi.responses import FileResponse, HTMLResponse, RedirectResponse, Response
from fastapi.templating import Jinja2Templates

from api.dashboard import present
from api.dashboard.workers import watch
from api.deps import COOKIE_NAME, current_owner, owned_job, owner_for_token, owner_from_request
from api.routes.jobs import job_status, links
from services.pipeline.jobs import Job, find_job, iter_jobs
from services.pipeline.state import ACTIVE_JOB_STATES, RETRYABLE_JOB_STATES
from services.scene.builtin import builtin_names
from workers.celery_app import BROKER_ERRORS, redis_url
from workers.ledger import unreachable

PACKAGE = Path(__file__).resolve().parent
STATIC_TYPES = {"dashboard.css": "text/css; charset=utf-8", "dashboard.js": "text/javascript; charset=utf-8"}
COOKIE_MAX_AGE_S = 30 * 24 * 3600

templates = Jinja2Templates(directory=str(PACKAGE / "templates"))
templates.env.filters.update(duration=present.duration, clock=present.clock_utc, iso=present.iso_utc)
templates.env.globals.update(ago=present.ago, ACTIVE_STATES=ACTIVE_JOB_STATES, RETRYABLE_STATES=RETRYABLE_JOB_STATES)

router = APIRouter(include_in_schema=False)


def _page(request: Request, name: str, context: dict, status_code: int = 200) -> HTMLResponse:
    response = templates.TemplateResponse(request, name, {"now": time.time(), **context}, status_code=status_code)
    response.headers["Cache-Control"] = "no-store"
    return response


def _problem(request: Request, status_code: int, title: str, message: str, owner: str | None = None) -> HTMLResponse:
    return _page(request, "problem.html", {"title": title, "message": message, "owner": owner}, status_code)


def _owner_jobs(owner: str) -> list[dict]:
    return [job_status(job).model_dump(mode="json") for job in iter_jobs() if job.owner == owner]


def _report(job: Job) -> dict | None:
    try:
        return json.loads(job.layout.report.read_text())
    except (FileNotFoundError, ValueError):
        return None


def _versioned(url: str, path: Path) -> str | None:
    """The URL with the file's mtime, so a frame redone by a retry is fetched anew;
    None while the file does not exist."""
    try:
        return f"{url}?v={path.stat().st_mtime_ns}"
    except FileNotFoundError:
        return None


def _previews(job: Job) -> list[dict]:
    frames = links(job.id).frames
    shown = []
    for t in job.spec.frame_range:
        shown.append({
            "t": t,
            "noisy": _versioned(frames.format(t=t, name="noisy.png"), job.layout.noisy_preview(t)),
            "filtered": _versioned(frames.format(t=t, name="preview.png"), job.layout.preview(t)),
        })
    return shown


def _panels(job: Job, status: dict) -> dict:
    report = _report(job)
    modelled, dropped = present.report_components(report)
    base = f"/dashboard/jobs/{job.id}"
    return {
        "job": job,
        "status": status,
        "previews": _previews(job),
        "report": report,
        "modelled": modelled,
        "dropped": dropped,
        "figures": present.report_figures(report),
        "timings": status["timings"] or (report or {}).get("timings") or {},
        "contact_sheet": _versioned(f"{base}/contact.png", job.layout.contact_sheet),
        "animation": _versioned(f"{base}/animation.mp4", job.layout.animation_mp4),
        "log_name": present.log_name,
    }


def _redis_down() -> None:
    """Raise at once where Redis does not answer a ping: the ledger's own client rides
    out an outage for a minute, and a page, or a fragment polled every 2 s, would hold
    a thread of the API's pool all that time."""
    problem = unreachable(redis_url())
    if problem is not None:
        raise redis.ConnectionError(problem)


@router.get("/", response_class=HTMLResponse)
def home(request: Request):
    owner = owner_from_request(request)
    if owner is None:
        return _page(request, "signin.html", {})
    try:
        _redis_down()
        jobs = _owner_jobs(owner)
    except BROKER_ERRORS as error:
        return _problem(request, 503, "The farm is unavailable", f"Its Redis does not answer: {error}", owner)
    return _page(request, "index.html", {"owner": owner, "jobs": jobs, "builtins": builtin_names()})


@router.post("/signin", response_class=HTMLResponse)
def signin(request: Request, token: str = Form("")):
    token = token.strip()
    if owner_for_token(token) is None:
        return _page(request, "signin.html", {"error": "This farm does not know that token."}, 401)
    response = RedirectResponse("/", status_code=303)
    # HttpOnly: no script can read it; SameSite=Strict: no other site's form can use it.
    response.set_cookie(COOKIE_NAME, token, max_age=COOKIE_MAX_AGE_S, path="/", httponly=True, samesite="strict",
                        secure=request.url.scheme == "https")
    return response


@router.post("/signout")
def signout() -> Response:
    response = RedirectResponse("/", status_code=303)
    response.delete_cookie(COOKIE_NAME, path="/")
    return response


@router.get("/jobs/{job_id}", response_class=HTMLResponse)
def job_page(request: Request, job_id: str):
    owner = owner_from_request(request)
    if owner is None:
        return RedirectResponse("/", status_code=303)
    job = find_job(job_id)
    if job is None or job.owner != owner:  # another owner's job is no more there than a missing one
        return _problem(request, 404, "No such job", f"You have no job {job_id}.", owner)
    try:
        _redis_down()
        status = job_status(job).model_dump(mode="json")
    except BROKER_ERRORS as error:
        return _problem(request, 503, "The farm is unavailable", f"Its Redis does not answer: {error}", owner)
    context = _panels(job, status)
    return _page(request, "job.html", {**context, "owner": owner, "rows": present.grid_rows(status),
                                       "finalize": present.finalize_cell(status)})


@router.get("/dashboard/jobs", response_class=HTMLResponse)
def jobs_fragment(request: Request, owner: str = Depends(current_owner)):
    _redis_down()  # the API's 503 (api/app.py); the page keeps the list it has
    return _page(request, "_jobs.html", {"jobs": _owner_jobs(owner)})


@router.get("/dashboard/workers", response_class=HTMLResponse)
def workers_fragment(request: Request, owner: str = Depends(current_owner)):
    try:
        seen, problem = watch.seen(owner), None
    except (*BROKER_ERRORS, OSError) as error:  # the broker is down: say so in place of the list
        seen, problem = [], str(error)
    return _page(request, "_workers.html", {"workers": seen, "problem": problem})


@router.get("/dashboard/jobs/{job_id}/panels", response_class=HTMLResponse)
def panels_fragment(request: Request, job: Job = Depends(owned_job)):
    _redis_down()
    return _page(request, "_panels.html", _panels(job, job_status(job).model_dump(mode="json")))


@router.get("/dashboard/jobs/{job_id}/contact.png")
def contact_sheet(job: Job = Depends(owned_job)) -> FileResponse:
    if not job.layout.contact_sheet.is_file():
        raise HTTPException(404, "the contact sheet is made when every frame is filtered")
    return FileResponse(job.layout.contact_sheet, media_type="image/png")


@router.get("/dashboard/jobs/{job_id}/animation.mp4")
def animation(job: Job = Depends(owned_job)) -> FileResponse:
    if not job.layout.animation_mp4.is_file():
        raise HTTPException(404, "no animation: the job has not finished, or its worker has no ffmpeg")
    return FileResponse(job.layout.animation_mp4, media_type="video/mp4")


@router.get("/dashboard/static/{name}")
def static(name: str) -> FileResponse:
    if name not in STATIC_TYPES:
        raise HTTPException(404, f"no static file {name!r}")
    return FileResponse(PACKAGE / "static" / name, media_type=STATIC_TYPES[name],
                        headers={"Cache-Control": "no-cache"})
