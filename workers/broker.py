"""Which stage messages the broker still holds, read atomically from kombu's Redis keys,
and the lease a running stage holds on its own.

A message is in one of two places while it is alive: a queue's priority list (waiting),
or kombu's `unacked` hash (delivered to a worker, not yet acknowledged; restored to its
list if that worker vanishes). One place loses it: a worker's BRPOP pops the message
and Redis goes away before the worker writes it into `unacked`. Nothing brings such a
message back, so the scheduler asks here which of its queued stages' messages exist.
"""
from __future__ import annotations

import logging
import threading
import time

import redis

from services.pipeline.graph import TaskKey
from workers.celery_app import MAX_PRIORITY, QUEUES, SEP, UNACKED_INDEX_KEY, UNACKED_KEY

log = logging.getLogger("pathfarm.broker")
# Renewals per visibility timeout, and the longest gap between two: a lease survives a
# few missed renewals (a Redis restart, a busy interpreter) before it lapses.
RENEWALS_PER_TIMEOUT = 4
LONGEST_RENEWAL_GAP_S = 15.0

# KEYS: the unacked hash, then every priority list. ARGV: the task ids to look for.
# Returns those found. One script, so no message is missed while it moves between keys.
_PRESENT = """
local wanted = {}
for i = 1, #ARGV do wanted[ARGV[i]] = true end
local found = {}
local function look(raw, unwrap)
  local ok, message = pcall(cjson.decode, raw)
  if not ok then return end
  if unwrap then message = message[1] end
  local headers = type(message) == 'table' and message.headers
  local id = type(headers) == 'table' and headers.id
  if id and wanted[id] then found[id] = true end
end
for _, raw in ipairs(redis.call('HVALS', KEYS[1])) do look(raw, true) end
for i = 2, #KEYS do
  for _, raw in ipairs(redis.call('LRANGE', KEYS[i], 0, -1)) do look(raw, false) end
end
local out = {}
for id in pairs(found) do table.insert(out, id) end
return out
"""


def message_id(job_id: str, gen: str, key: TaskKey) -> str:
    """The Celery task id of a stage instance's message: one per generation, so every
    send of it (a retry, a resend) is known as the same message."""
    return f"{job_id}.{gen}.{key}"


def priority_lists() -> list[str]:
    """kombu's Redis list names: the queue itself for priority 0, `queue:N` above."""
    return [queue if priority == 0 else f"{queue}{SEP}{priority}"
            for queue in QUEUES for priority in range(MAX_PRIORITY + 1)]


def messages_present(client: redis.Redis, ids: list[str]) -> set[str]:
    """Those of `ids` whose message waits in a queue or is delivered and unacknowledged."""
    if not ids:
        return set()
    lists = priority_lists()
    return set(client.eval(_PRESENT, 1 + len(lists), UNACKED_KEY, *lists, *ids))


class MessageLease:
    """Keeps the message of a running stage from being delivered to another worker.

    kombu's Redis transport gives an unacknowledged message back to its queue once its
    delivery time in `unacked_index` is older than the visibility timeout, whether or
    not the worker that took it is still running it: a stage longer than the timeout
    would run twice and count its first start as a lost worker. While the stage runs,
    a thread moves that time forward, so the message comes back only after its worker
    stopped renewing (killed with its machine, say) for the whole timeout.

    `ZADD XX` only updates: a message already acknowledged, or already given back, is
    not brought into the index again."""

    def __init__(self, client: redis.Redis, delivery_tag: str | None, visibility_timeout_s: float):
        self.client = client
        self.delivery_tag = delivery_tag
        self.every_s = min(LONGEST_RENEWAL_GAP_S, visibility_timeout_s / RENEWALS_PER_TIMEOUT)
        self._stopped = threading.Event()
        self._thread = threading.Thread(target=self._renew_until_stopped, name="pathfarm-lease", daemon=True)

    def __enter__(self) -> "MessageLease":
        if self.delivery_tag:  # none when a task runs outside a worker
            self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stopped.set()
        if self._thread.is_alive():
            self._thread.join()

    def renew(self) -> None:
        self.client.zadd(UNACKED_INDEX_KEY, {self.delivery_tag: time.time()}, xx=True)

    def _renew_until_stopped(self) -> None:
        while not self._stopped.wait(self.every_s):
            try:
                self.renew()
            except redis.RedisError as error:  # the next renewal tries again; the stage runs on
                log.warning("renewing the lease of message %s failed: %s", self.delivery_tag, error)
