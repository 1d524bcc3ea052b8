"""/api/v1/healthz (Redis and the store answer) and /api/v1/metrics (Prometheus)."""
from __future__ import annotations

import os

from fastapi import APIRouter
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily

from api.models import Health
from services.pipeline.jobs import iter_jobs, store_root
from services.pipeline.state import JOB_STATES
from workers import scheduler
from workers.celery_app import redis_url
from workers.ledger import DURATION_BUCKETS, unreachable

router = APIRouter(tags=["system"])


def health() -> tuple[Health, int]:
    problem = unreachable(redis_url())
    redis_state = "ok" if problem is None else f"unreachable: {problem}"
    store = store_root()
    store_state = "ok" if store.is_dir() and os.access(store, os.W_OK) else f"{store} is not a writable folder"
    ok = redis_state == "ok" and store_state == "ok"
    return Health(status="ok" if ok else "degraded", redis=redis_state, store=store_state), 200 if ok else 503


@router.get("/healthz", response_model=Health, responses={503: {"model": Health, "description": "Redis or the store is down"}})
def healthz() -> JSONResponse:
    report, code = health()
    return JSONResponse(report.model_dump(), status_code=code)


class FarmCollector:
    """Reads the farm's counters from Redis at scrape time, so every worker's tasks
    count, whichever process ran them."""

    def collect(self):
        jobs = GaugeMetricFamily("pathfarm_jobs", "jobs in the store by state", labels=["state"])
        by_state = dict.fromkeys(JOB_STATES, 0)
        for job in iter_jobs():
            by_state[scheduler.status(job)["state"]] += 1
        for state, count in by_state.items():
            jobs.add_metric([state], count)
        yield jobs

        tasks, durations = scheduler.ledger().metrics()
        counter = CounterMetricFamily("pathfarm_tasks", "stage instances by stage and outcome", labels=["stage", "outcome"])
        for name, count in sorted(tasks.items()):
            stage, outcome = name.split(":", 1)
            counter.add_metric([stage, outcome], count)
        yield counter

        histogram = HistogramMetricFamily("pathfarm_stage_duration_seconds", "wall time of successful stage runs",
                                          labels=["stage"])
        stages = sorted({name.split(":", 1)[0] for name in durations})
        for stage in stages:
            buckets = [(f"{bound:g}", durations.get(f"{stage}:le:{bound}", 0.0)) for bound in DURATION_BUCKETS]
            buckets.append(("+Inf", durations.get(f"{stage}:count", 0.0)))
            histogram.add_metric([stage], buckets, durations.get(f"{stage}:sum", 0.0))
        yield histogram


_registry = CollectorRegistry()
_registry.register(FarmCollector())


@router.get("/metrics", response_class=Response,
            responses={200: {"content": {CONTENT_TYPE_LATEST: {}}, "description": "Prometheus text format"}})
def metrics() -> Response:
    return Response(generate_latest(_registry), media_type=CONTENT_TYPE_LATEST)
