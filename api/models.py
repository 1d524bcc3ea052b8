"""The API's request and response models (OpenAPI at /docs)."""
from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field

from services.pipeline.spec import JobSpec

JobState = Literal["queued", "running", "done", "failed", "cancelled"]
StageStateName = Literal["pending", "running", "done", "failed"]


class FieldError(BaseModel):
    field: str = Field(description="what was wrong, e.g. spec.spp, bundle, job_id")
    message: str


class ErrorResponse(BaseModel):
    detail: str = Field(description="one line naming the bad field(s)")
    errors: list[FieldError] = Field(default_factory=list)


class JobLinks(BaseModel):
    self: str
    events: str
    report: str
    cancel: str
    retry: str
    frames: str = Field(description="template: replace {t} and {name} (render.exr, flow.exr, filtered.exr, preview.png, "
                                    "noisy.png)")
    logs: str = Field(description="template: replace {name} (render-0003, flow-0003, filter-0003, finalize)")


class JobCreated(BaseModel):
    id: str
    status: JobState = Field(description="the job's state (DESIGN.md's name for it here)")
    state: JobState = Field(description="the same, under the name GET /jobs/{id} gives it, so a client that "
                                        "creates and then polls reads one field")
    links: JobLinks


class StageState(BaseModel):
    state: StageStateName
    queued: bool = Field(description="dispatched, waiting for a worker")
    attempts: int
    seconds: float | None = None
    started: float | None = None
    finished: float | None = None
    worker: str | None = Field(None, description="host of the worker process that ran it last")
    pid: int | None = Field(None, description="that process' id")
    error: str | None = None


class FrameState(BaseModel):
    t: int
    render: StageState
    flow: StageState | None = Field(None, description="flow from t to t+1; absent for the last frame or a spatial filter")
    filter: StageState


class StageTiming(BaseModel):
    count: int
    total_s: float
    mean_s: float
    max_s: float


class StageError(BaseModel):
    task: str
    stage: str
    frame: int | None
    error: str | None
    attempts: int


class JobSummary(BaseModel):
    id: str
    state: JobState
    created: float
    priority: int
    scene: str | None
    done: int
    total: int
    progress: float
    links: JobLinks


class JobStatus(JobSummary):
    owner: str
    frames: list[FrameState]
    finalize: StageState
    frame_range: tuple[int, int]
    started: float | None
    finished: float | None
    eta_s: float | None = Field(description="seconds until done, estimated from the finished stages' run times")
    eta_at: float | None = Field(description="when eta_s was estimated (epoch seconds): a status is cached until "
                                             "the job changes, so count down from then")
    timings: dict[str, StageTiming]
    errors: list[StageError]
    spec: JobSpec
    live: bool = Field(description="false when Redis holds nothing of the job and this was rebuilt from its files")


class JobList(BaseModel):
    jobs: list[JobSummary]


class Health(BaseModel):
    status: Literal["ok", "degraded"]
    redis: str
    store: str
