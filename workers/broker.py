"""Which stage messages the broker still holds, read atomically from kombu's Redis keys,
and the lease a running stage holds on its own.

A message is in one of two places while it is alive: a queue's priority list (waiting),
or kombu's `unacked` hash (delivered to a worker, not yet acknowledged; restored to its
list if that worker vanishes). One place loses it: a worker's BRPOP pops the message
and Redis goes away before the worker writes it into `unacked`. Nothing brings such a
message back, so the scheduler asks here which of its queued stages' messages exist.
"""
from __future__ import annotations

import time

import redis

from services.pipeline.graph import TaskKey
from workers.celery_app import MAX_PRIORITY, QUEUES, SEP, UNACKED_INDEX_KEY, UNACKED_KEY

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


def renewal_interval_s(visibility_timeout_s: float) -> float:
    return min(LONGEST_RENEWAL_GAP_S, visibility_timeout_s / RENEWALS_PER_TIMEOUT)


def renew_lease(client: redis.Redis, delivery_tag: str) -> None:
    """Keep a running stage's message from being delivered to another worker.

    kombu's Redis transport gives an unacknowledged message back to its queue once its
    delivery time in `unacked_index` is older than the visibility timeout, whether or
    not the worker that took it is still running it: a stage longer than the timeout
    would run twice and count its first start as a lost worker. Moving that time
    forward while the stage runs (workers/heartbeat.py) means the message comes back
    only after its worker stopped renewing (killed with its machine, say) for the whole
    timeout. `XX` only updates: a message already acknowledged, or already given back,
    is not brought into the index again."""
    client.zadd(UNACKED_INDEX_KEY, {delivery_tag: time.time()}, xx=True)
