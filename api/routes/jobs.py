"""/api/v1/jobs: create, list, read, follow (SSE), download, cancel, retry, delete.
Thin: every decision is in services.pipeline or workers.scheduler."""
from __future__ import annotations

import asyncio
import json
import re
import shutil
import time
import uuid
from enum import Enum
from pathlib import Path

from fastapi import APIRouter, Depends, HTTPException, Request, status
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, JSONResponse, PlainTextResponse, Response, StreamingResponse
from pydantic import ValidationError

from api.deps import current_owner, owned_job
from api.live import LiveStatus
from api.models import ErrorResponse, JobCreated, JobLinks, JobList, JobStatus, JobSummary
from api.uploads import SPEC_FIELD_LIMIT, UploadError, read_form
from services.pipeline.jobs import BUILTIN_PREFIX, Job, JobError, create_job, delete_job, iter_jobs, store_root
from services.pipeline.spec import JobSpec, loads_user_json
from services.pipeline.state import ACTIVE_JOB_STATES, RETRYABLE_JOB_STATES, TERMINAL_JOB_STATES
from services.settings import get_settings
from workers import scheduler

API_PREFIX = "/api/v1"
LOG_NAME_PATH = r"^((render|flow|filter)-\d{4,}|finalize)$"  # TTTT pads to four digits, never cuts
SSE_POLL_S = 0.25
SSE_KEEPALIVE_S = 15.0

router = APIRouter(prefix="/jobs", tags=["jobs"])

ERRORS = {
    401: {"model": ErrorResponse, "description": "no or unknown token"},
    404: {"model": ErrorResponse, "description": "no such job (or not yours)"},
    422: {"model": ErrorResponse, "description": "a bad field, named in the message"},
}

CREATE_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "application/json": {"schema": {"$ref": "#/components/schemas/JobSpec"}},
            "multipart/form-data": {"schema": {
                "type": "object",
                "required": ["bundle"],
                "properties": {
                    "bundle": {"type": "string", "format": "binary",
                               "description": ".zip with the scene .xml at its root (beside it only .xml "
                                              "files it includes), or a bare .xml"},
                    "spec": {"type": "string", "description": "the job spec as JSON (without scene)"},
                },
            }},
        },
    }
}


class FrameFile(str, Enum):
    render = "render.exr"
    flow = "flow.exr"
    filtered = "filtered.exr"
    preview = "preview.png"
    noisy = "noisy.png"


def links(job_id: str) -> JobLinks:
    base = f"{API_PREFIX}/jobs/{job_id}"
    return JobLinks(self=base, events=f"{base}/events", report=f"{base}/report", cancel=f"{base}/cancel",
                    retry=f"{base}/retry", frames=f"{base}/frames/{{t}}/{{name}}", logs=f"{base}/logs/{{name}}")


class SpecInvalid(Exception):
    def __init__(self, errors: list[tuple[str, str]]):
        super().__init__("; ".join(f"{field}: {message}" for field, message in errors))
        self.errors = errors


def spec_errors(error: ValidationError) -> list[tuple[str, str]]:
    """(field, message) pairs, the field dotted from `spec`: spec.spp, spec.animation.tracks.0.target."""
    found = []
    for item in error.errors():
        field = ".".join(["spec", *(str(part) for part in item["loc"])])
        found.append((field, item["msg"].removeprefix("Value error, ")))
    return found


def parse_spec(data) -> JobSpec:
    if not isinstance(data, dict):
        raise JobError("spec", "the spec must be a JSON object")
    try:
        return JobSpec.model_validate(data)
    except ValidationError as error:
        raise SpecInvalid(spec_errors(error)) from None


async def _json_body(request: Request) -> dict:
    body = b""
    async for chunk in request.stream():
        body += chunk
        if len(body) > SPEC_FIELD_LIMIT:
            raise UploadError(413, "body", f"a JSON job spec is limited to {SPEC_FIELD_LIMIT} bytes")
    try:
        return loads_user_json(body)
    except (ValueError, UnicodeDecodeError) as error:
        raise JobError("body", f"body is not valid JSON: {error}") from None


@router.post("", status_code=status.HTTP_201_CREATED, response_model=JobCreated, openapi_extra=CREATE_BODY,
             responses={**ERRORS, 413: {"model": ErrorResponse, "description": "upload over the size limit"},
                        415: {"model": ErrorResponse, "description": "neither JSON nor multipart"}})
async def create(request: Request, owner: str = Depends(current_owner)) -> JobCreated:
    """A job from a JSON spec with `scene: builtin:NAME`, or from a multipart upload of
    `bundle` (.zip or bare .xml) and `spec` (JSON text)."""
    content_type = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if content_type == "application/json":
        spec = parse_spec(await _json_body(request))
        if not spec.scene or not spec.scene.startswith(BUILTIN_PREFIX):
            raise JobError("spec.scene", "a JSON body needs scene: builtin:NAME; upload your own scene as "
                                         "multipart/form-data with a bundle")
        job = await run_in_threadpool(create_job, spec, spec.scene, owner=owner)
    elif content_type == "multipart/form-data":
        folder = store_root() / ".uploads" / uuid.uuid4().hex
        folder.mkdir(parents=True)
        try:
            form = await read_form(request, folder, get_settings().limits.upload_bytes)
            if form.bundle is None:
                raise JobError("bundle", "a multipart job needs a file field named bundle (.zip or .xml)")
            try:
                data = loads_user_json(form.spec_text) if form.spec_text else {}
            except ValueError as error:
                raise JobError("spec", f"spec is not valid JSON: {error}") from None
            spec = parse_spec(data)
            if spec.scene:
                raise JobError("spec.scene", "give a bundle or scene: builtin:NAME, not both")
            job = await run_in_threadpool(create_job, spec, form.bundle, owner=owner)
        finally:
            shutil.rmtree(folder, ignore_errors=True)
    else:
        raise HTTPException(status.HTTP_415_UNSUPPORTED_MEDIA_TYPE,
                            "send application/json (a spec with scene: builtin:NAME) or multipart/form-data (bundle, spec)")
    try:
        await run_in_threadpool(scheduler.submit, job)
    except BaseException:
        await run_in_threadpool(delete_job, job)  # a job nobody will run must not linger
        raise
    return JobCreated(id=job.id, status="queued", state="queued", links=links(job.id))


def job_status(job: Job) -> JobStatus:
    summary = scheduler.status(job)
    return JobStatus.model_validate({**summary, "links": links(job.id)})


@router.get("", response_model=JobList, responses={401: ERRORS[401]})
def list_jobs(owner: str = Depends(current_owner)) -> JobList:
    """The caller's jobs, newest first."""
    jobs = []
    for job in iter_jobs():
        if job.owner != owner:
            continue
        summary = scheduler.status(job)
        jobs.append(JobSummary.model_validate({**summary, "links": links(job.id)}))
    return JobList(jobs=jobs)


@router.get("/{job_id}", response_model=JobStatus, responses=ERRORS)
async def get_job(request: Request, job: Job = Depends(owned_job)) -> Response:
    """State, per-frame per-stage state, progress, ETA, timings and errors."""
    live = request.app.state.live
    body = await _status_body(live, job, await live.version(job.id))
    return Response(body, media_type="application/json")


async def _status_body(live: LiveStatus, job: Job, version: str | None) -> bytes:
    """The job's status as JSON, built once per ledger version for every poller and
    every event stream of the job."""
    body = live.cached(job.id, version)
    if body is None:
        body = (await run_in_threadpool(job_status, job)).model_dump_json().encode()
        live.remember(job.id, version, body)
    return body


@router.get("/{job_id}/events", responses=ERRORS,
            response_class=StreamingResponse,
            description="Server-sent events: `status` (the job status as JSON) whenever it changes, `end` when the job "
                        "is done, failed or cancelled.")
async def events(request: Request, job: Job = Depends(owned_job)):
    async def stream():
        seen: object = object()
        beat = time.monotonic()
        while not await request.is_disconnected():
            live = request.app.state.live
            version = await live.version(job.id)
            if version != seen or version is None:
                if not job.layout.meta.exists():
                    yield "event: end\ndata: {\"state\": \"deleted\"}\n\n"
                    return
                seen = version
                current = (await _status_body(live, job, version)).decode()
                yield f"event: status\ndata: {current}\n\n"
                if json.loads(current)["state"] in TERMINAL_JOB_STATES:
                    yield f"event: end\ndata: {current}\n\n"
                    return
                beat = time.monotonic()
            elif time.monotonic() - beat > SSE_KEEPALIVE_S:
                yield ": keepalive\n\n"
                beat = time.monotonic()
            await asyncio.sleep(SSE_POLL_S if version is not None else 1.0)

    return StreamingResponse(stream(), media_type="text/event-stream",
                             headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})


def _frame_path(job: Job, t: int, name: FrameFile) -> Path:
    layout = job.layout
    return {FrameFile.render: layout.render, FrameFile.flow: layout.flow, FrameFile.filtered: layout.filtered,
            FrameFile.preview: layout.preview, FrameFile.noisy: layout.noisy_preview}[name](t)


@router.get("/{job_id}/frames/{t}/{name}", responses={**ERRORS, 200: {"content": {
    "image/x-exr": {}, "image/png": {}}, "description": "the frame file"}}, response_class=FileResponse)
def frame_file(t: int, name: FrameFile, job: Job = Depends(owned_job)):
    """A frame's render, flow or filtered EXR, or its filtered / noisy preview PNG."""
    if t not in job.spec.frame_range:
        raise HTTPException(404, f"frame {t} is not in the job's frames {job.spec.frame_range.start}:"
                                 f"{job.spec.frame_range.stop}")
    path = _frame_path(job, t, name)
    if not path.is_file():
        raise HTTPException(404, f"{name.value} of frame {t} does not exist (yet)")
    media = "image/png" if name.value.endswith(".png") else "image/x-exr"
    return FileResponse(path, media_type=media, filename=f"{job.id}-{t:04d}-{name.value}")


@router.get("/{job_id}/report", responses=ERRORS)
def report(job: Job = Depends(owned_job)) -> JSONResponse:
    """report.json: components modelled and why, timings per stage, errors."""
    if not job.layout.report.is_file():
        raise HTTPException(404, "the report is written when the job is done")
    return JSONResponse(json.loads(job.layout.report.read_text()))


@router.get("/{job_id}/logs/{name}", responses=ERRORS, response_class=PlainTextResponse)
def log(name: str, job: Job = Depends(owned_job)) -> PlainTextResponse:
    """A stage's log (every attempt, with tracebacks): name is render-0003, flow-0003, filter-0003 or finalize."""
    if not re.fullmatch(LOG_NAME_PATH, name):
        raise HTTPException(404, f"no log {name!r}: names are render-TTTT, flow-TTTT, filter-TTTT or finalize")
    path = job.layout.log(name)
    if not path.is_file():
        raise HTTPException(404, f"no log {name} (the stage has not run)")
    return PlainTextResponse(path.read_text(errors="replace"))


def _conflict(job: Job, allowed: tuple[str, ...], action: str) -> JobStatus:
    current = job_status(job)
    if current.state not in allowed:
        raise HTTPException(status.HTTP_409_CONFLICT, f"cannot {action} a {current.state} job")
    return current


@router.post("/{job_id}/cancel", response_model=JobStatus,
             responses={**ERRORS, 409: {"model": ErrorResponse, "description": "the job has ended"}})
def cancel(job: Job = Depends(owned_job)) -> JobStatus:
    """Stop the job's queued and running stages; it becomes cancelled."""
    _conflict(job, ACTIVE_JOB_STATES, "cancel")
    scheduler.cancel(job)
    return job_status(job)


@router.post("/{job_id}/retry", response_model=JobStatus, status_code=status.HTTP_202_ACCEPTED,
             responses={**ERRORS, 409: {"model": ErrorResponse, "description": "nothing to retry"}})
def retry(job: Job = Depends(owned_job)) -> JobStatus:
    """Queue the failed stages (of a failed or cancelled job) again; done work stays."""
    _conflict(job, RETRYABLE_JOB_STATES, "retry")
    scheduler.retry(job)
    return job_status(job)


@router.delete("/{job_id}", status_code=status.HTTP_204_NO_CONTENT, responses=ERRORS, response_class=Response)
def delete(request: Request, job: Job = Depends(owned_job)) -> Response:
    """Stop the job and remove its files."""
    scheduler.forget(job)
    if not delete_job(job):  # another request deleted it since `owned_job` found it
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no job {job.id}")
    request.app.state.live.forget(job.id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)
