"""What a running stage's worker does every few seconds beside the stage, on a thread of
its pool process (the parallel kernels release the GIL, so it keeps time while they run):

- renews the lease on the stage's message (`broker.renew_lease`), so the broker gives
  the message to another worker only once this one stopped renewing for the whole
  visibility timeout, never while the stage runs, however long;
- stops the stage when its job was cancelled or deleted (Redis holds nothing of it and
  its spec is gone), as the cancel's revoke would have: the revoke is a broadcast, and a
  worker that was reconnecting to Redis when it went out never hears it. SIGKILL, the
  revoke's own signal: the pool replaces the process, and the message, given back,
  finds the job cancelled (or gone) and is acknowledged.

A stage whose job's state was rebuilt as another generation meanwhile (Redis lost its
data, or a cancel was retried within one beat) runs on: its outputs are good for the
new generation, whose message for it then finds them there.
"""
from __future__ import annotations

import logging
import os
import signal
import threading

import redis

from services.store.layout import JobLayout
from workers.broker import renew_lease, renewal_interval_s
from workers.ledger import Ledger

log = logging.getLogger("pathfarm.heartbeat")


class Heartbeat:
    def __init__(self, ledger: Ledger, job_id: str, layout: JobLayout, delivery_tag: str | None,
                 visibility_timeout_s: float):
        self.ledger, self.job_id, self.layout = ledger, job_id, layout
        self.delivery_tag = delivery_tag
        self.every_s = renewal_interval_s(visibility_timeout_s)
        self._stopped = threading.Event()
        self._thread = threading.Thread(target=self._beat_until_stopped, name="pathfarm-heartbeat", daemon=True)

    def __enter__(self) -> "Heartbeat":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stopped.set()
        # A beat riding out a Redis outage need not hold the finished stage up: once
        # stopped, a late beat kills nothing, and its renewal of an acknowledged
        # message changes nothing (XX).
        self._thread.join(timeout=1.0)

    def unwanted(self) -> str | None:
        """Why the ledger no longer wants this stage run, or None."""
        known, cancelled = self.ledger.standing(self.job_id)
        if cancelled:
            return "cancelled"
        return "deleted" if not known and not self.layout.spec.exists() else None

    def beat(self) -> None:
        if self.delivery_tag:  # none when a task runs outside a worker
            renew_lease(self.ledger.redis, self.delivery_tag)
        why = self.unwanted()
        if why and not self._stopped.is_set():
            log.warning("job %s was %s while one of its stages ran here; stopping it", self.job_id, why)
            os.kill(os.getpid(), signal.SIGKILL)

    def _beat_until_stopped(self) -> None:
        while not self._stopped.wait(self.every_s):
            try:
                self.beat()
            except redis.RedisError as error:  # the next beat tries again; the stage runs on
                log.warning("heartbeat of a stage of job %s: Redis unavailable (%s)", self.job_id, error)
            except Exception:  # a beat that fails for another reason must not end the beats
                log.exception("heartbeat of a stage of job %s failed", self.job_id)
