"""The one Celery app and all of its configuration.

Long CPU tasks on Redis, done the careful way:
- `task_acks_late` + `worker_prefetch_multiplier=1`: a message is acknowledged only
  after its stage finished, and a worker holds no message beyond the one it runs, so
  a dead worker loses nothing and a priority-9 job does not wait behind a prefetched
  backlog;
- `task_reject_on_worker_lost`: a worker process killed mid-stage puts the message
  back; Celery alone would then redeliver a poisoned frame forever, so the ledger
  counts starts and fails a stage after `task_attempts` (workers/ledger.py);
- the broker's visibility timeout (after which an unacknowledged message is delivered
  again) is minutes, from settings, and a running stage renews its message's lease
  (workers/heartbeat.py), so only a worker that stopped renewing (its machine gone) loses
  its message, and a stage may run for any length of time;
- a worker stopped by SIGQUIT (a cold shutdown, as docker compose stops one) gives its
  running stage `worker_stop_wait_s` to finish, then stops it and puts its message
  back at the head of its queue for another worker at once, where a warm shutdown
  (SIGTERM) cut short by a SIGKILL left it unacknowledged for the whole visibility
  timeout;
- renders go to the `render` queue, flow/filter/finalize to `post`, so post-processing
  is never starved behind a long render backlog: queues are read in the order given
  (`queue_order_strategy=priority`), post before render, so a worker that just
  finished a render takes the flow it unblocked before the next render. Job priority
  maps onto Redis' priority lists and comes first (kombu: 0 is served first, so
  priority 9 -> list 0): an urgent job's render beats a routine job's filter.
"""
from __future__ import annotations

import redis
from celery import Celery
from kombu.exceptions import OperationalError

from services.settings import get_settings

DEFAULT_REDIS_URL = "redis://127.0.0.1:6379/0"
RENDER_QUEUE = "render"
POST_QUEUE = "post"
QUEUES = (POST_QUEUE, RENDER_QUEUE)  # a worker of both serves post first, at each priority
TASK_NAMES = {"render": "pathfarm.render", "flow": "pathfarm.flow", "filter": "pathfarm.filter",
              "finalize": "pathfarm.finalize"}
MAX_PRIORITY = 9
SEP = ":"  # kombu names a queue's priority lists `post`, `post:1`, ... `post:9`
UNACKED_KEY = "unacked"  # kombu's hash of delivered, unacknowledged messages (workers/broker.py reads it)
UNACKED_INDEX_KEY = "unacked_index"  # kombu's delivery tag -> delivery time (workers/broker.py renews it)
# What Redis going away raises: redis-py's errors from the ledger's own calls, kombu's
# OperationalError (no subclass of them) from anything that goes through Celery's
# connection (publishing, revoking, inspecting workers).
BROKER_ERRORS = (redis.RedisError, OperationalError)


def redis_url() -> str:
    return get_settings().redis_url or DEFAULT_REDIS_URL


def queue_for(stage: str) -> str:
    return RENDER_QUEUE if stage == "render" else POST_QUEUE


def broker_priority(job_priority: int) -> int:
    """Job priority (0 default .. 9 most urgent) -> kombu's Redis priority (0 first)."""
    return MAX_PRIORITY - job_priority


def make_app() -> Celery:
    settings = get_settings()
    visibility = settings.visibility_timeout_s
    app = Celery("pathfarm", broker=redis_url(), include=["workers.tasks"])
    app.conf.update(
        task_acks_late=True,
        worker_prefetch_multiplier=1,
        task_reject_on_worker_lost=True,
        task_acks_on_failure_or_timeout=True,
        task_ignore_result=True,
        result_backend=None,
        task_serializer="json",
        accept_content=["json"],
        task_default_queue=POST_QUEUE,
        task_routes={name: {"queue": queue_for(stage)} for stage, name in TASK_NAMES.items()},
        task_queue_max_priority=MAX_PRIORITY,
        task_default_priority=broker_priority(0),
        broker_transport_options={
            "visibility_timeout": visibility,
            "queue_order_strategy": "priority",
            "priority_steps": list(range(MAX_PRIORITY + 1)),
            "sep": SEP,
            "unacked_key": UNACKED_KEY,
            "unacked_index_key": UNACKED_INDEX_KEY,
            # look for messages of vanished workers often enough that a short
            # visibility timeout (tests, small farms) is honoured to within seconds
            "unacked_restore_interval": max(1, min(10, visibility // 5)),
            "unacked_restore_throttle": 1,
            "socket_timeout": 15,
            "socket_connect_timeout": 5,
            "health_check_interval": 15,
        },
        broker_connection_retry_on_startup=True,
        broker_connection_max_retries=None,
        broker_channel_error_retry=True,
        task_publish_retry=True,
        task_publish_retry_policy={"max_retries": 60, "interval_start": 0.1, "interval_step": 0.5, "interval_max": 2.0},
        # A lost broker connection must not kill running renders: their outputs are
        # still good, and the ledger makes a redelivery harmless.
        worker_cancel_long_running_tasks_on_connection_loss=False,
        worker_soft_shutdown_timeout=settings.worker_stop_wait_s,
        worker_hijack_root_logger=False,
        worker_send_task_events=False,
        worker_enable_remote_control=True,  # cancel revokes running stages
    )
    return app


app = make_app()
