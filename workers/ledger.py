"""The farm's live state in Redis, changed only by the Lua scripts below, each one
atomic: the dependency counters and exactly-once dispatch (no Celery chords), the
bounded attempt counter, cancellation.

Per job (`pathfarm:job:<id>`):
- the hash itself: `gen` (a fresh token each time the state is rebuilt from the store;
  a message of another generation is stale), `cancelled`, `version` (bumped by every
  change, what the SSE stream watches), `root`, `priority`, `owner`;
- `:tasks`: stage instance (`render:3`) -> its TaskRecord as JSON;
- `:remaining`: stage instance -> how many of its inputs are not done.

A stage's life: pending -> ready (its last input landed; claimed for dispatch by
exactly one finisher) -> queued (its message is published) -> running -> done | failed
(or back to queued for a retry). `ready` exists so that a finisher that dies between
claiming and publishing is covered: its redelivered message finds itself done and
publishes the dependents still `ready`.

The store stays the truth for outputs; this is a cache of it plus what is live.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import redis
from redis.backoff import ExponentialBackoff
from redis.retry import Retry

from services.pipeline.graph import TaskKey
from services.pipeline.state import TaskRecord, now

PREFIX = "pathfarm"
METRIC_TASKS = f"{PREFIX}:metrics:tasks"
METRIC_DURATIONS = f"{PREFIX}:metrics:durations"
DURATION_BUCKETS = (0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 300.0, 1800.0)


def job_key(job_id: str) -> str:
    return f"{PREFIX}:job:{job_id}"


def tasks_key(job_id: str) -> str:
    return f"{PREFIX}:job:{job_id}:tasks"


def remaining_key(job_id: str) -> str:
    return f"{PREFIX}:job:{job_id}:remaining"


_INIT = """
-- KEYS: job, tasks, remaining. ARGV: job id, gen, root, priority, owner,
-- then (task, record json, remaining inputs or -1 when done) triples
redis.call('DEL', KEYS[2], KEYS[3])
redis.call('HSET', KEYS[1], 'gen', ARGV[2], 'root', ARGV[3], 'priority', ARGV[4], 'owner', ARGV[5], 'cancelled', '0')
for i = 6, #ARGV, 3 do
  redis.call('HSET', KEYS[2], ARGV[i], ARGV[i + 1])
  if tonumber(ARGV[i + 2]) >= 0 then redis.call('HSET', KEYS[3], ARGV[i], ARGV[i + 2]) end
end
return redis.call('HINCRBY', KEYS[1], 'version', 1)
"""

_READY_AMONG = """
local function ready_among(tasks_key, first, argv)
  local out = {}
  for i = first, #argv do
    local raw = redis.call('HGET', tasks_key, argv[i])
    if raw and cjson.decode(raw).state == 'ready' then table.insert(out, argv[i]) end
  end
  return out
end
"""

_BEGIN = _READY_AMONG + """
-- KEYS: job, tasks. ARGV: gen, task, now, worker, pid, celery id, max attempts, dependents...
local job = redis.call('HMGET', KEYS[1], 'gen', 'cancelled')
if job[1] ~= ARGV[1] then return {'stale'} end
if job[2] == '1' then return {'cancelled'} end
local raw = redis.call('HGET', KEYS[2], ARGV[2])
if not raw then return {'stale'} end
local rec = cjson.decode(raw)
if rec.state == 'done' then
  local out = ready_among(KEYS[2], 8, ARGV)
  table.insert(out, 1, 'done')
  return out
end
if rec.state == 'failed' then return {'failed'} end
if rec.state == 'pending' then return {'stale'} end
if rec.state == 'running' then
  if rec.worker == ARGV[4] and tostring(rec.pid) == ARGV[5] and rec.task_id == ARGV[6] then
    return {'run', raw}  -- this very start, asked again after a lost reply
  end
  local lost = 'worker lost during attempt ' .. rec.attempts .. ' (' .. tostring(rec.worker) .. ')'
  table.insert(rec.errors, lost)
  rec.error = lost
end
if rec.attempts >= tonumber(ARGV[7]) then
  rec.state = 'failed'
  rec.finished = tonumber(ARGV[3])
  raw = cjson.encode(rec)
  redis.call('HSET', KEYS[2], ARGV[2], raw)
  redis.call('HINCRBY', KEYS[1], 'version', 1)
  return {'exhausted', raw}
end
rec.attempts = rec.attempts + 1
rec.state = 'running'
rec.started = tonumber(ARGV[3])
rec.worker = ARGV[4]
rec.pid = tonumber(ARGV[5])
rec.task_id = ARGV[6]
raw = cjson.encode(rec)
redis.call('HSET', KEYS[2], ARGV[2], raw)
redis.call('HINCRBY', KEYS[1], 'version', 1)
return {'run', raw}
"""

_FINISH = _READY_AMONG + """
-- KEYS: job, tasks, remaining. ARGV: gen, task, now, seconds, ran (1/0), dependents...
local job = redis.call('HMGET', KEYS[1], 'gen', 'cancelled')
if job[1] ~= ARGV[1] then return {'stale'} end
local raw = redis.call('HGET', KEYS[2], ARGV[2])
if not raw then return {'stale'} end
local rec = cjson.decode(raw)
if rec.state == 'done' then
  local out = ready_among(KEYS[2], 6, ARGV)
  table.insert(out, 1, raw)
  table.insert(out, 1, 'duplicate')
  return out
end
rec.state = 'done'
rec.finished = tonumber(ARGV[3])
rec.error = cjson.null
if ARGV[5] == '1' then
  rec.runs = rec.runs + 1
  rec.seconds = tonumber(ARGV[4])
end
raw = cjson.encode(rec)
redis.call('HSET', KEYS[2], ARGV[2], raw)
local out = {'ok', raw}
for i = 6, #ARGV do
  local left = redis.call('HINCRBY', KEYS[3], ARGV[i], -1)
  if left == 0 and job[2] ~= '1' then
    local dep = cjson.decode(redis.call('HGET', KEYS[2], ARGV[i]))
    if dep.state == 'pending' then
      dep.state = 'ready'
      dep.ready_at = tonumber(ARGV[3])
      redis.call('HSET', KEYS[2], ARGV[i], cjson.encode(dep))
      table.insert(out, ARGV[i])
    end
  end
end
redis.call('HINCRBY', KEYS[1], 'version', 1)
return out
"""

_MARK_SENT = """
-- KEYS: job, tasks. ARGV: gen, tasks...
if redis.call('HGET', KEYS[1], 'gen') ~= ARGV[1] then return 0 end
local n = 0
for i = 2, #ARGV do
  local raw = redis.call('HGET', KEYS[2], ARGV[i])
  if raw then
    local rec = cjson.decode(raw)
    if rec.state == 'ready' then
      rec.state = 'queued'
      redis.call('HSET', KEYS[2], ARGV[i], cjson.encode(rec))
      n = n + 1
    end
  end
end
redis.call('HINCRBY', KEYS[1], 'version', 1)
return n
"""

_FAIL_ATTEMPT = """
-- KEYS: job, tasks. ARGV: gen, task, now, error, max attempts, attempt
if redis.call('HGET', KEYS[1], 'gen') ~= ARGV[1] then return {'stale'} end
local raw = redis.call('HGET', KEYS[2], ARGV[2])
if not raw then return {'stale'} end
local rec = cjson.decode(raw)
if rec.state ~= 'running' or rec.attempts ~= tonumber(ARGV[6]) then
  -- asked again after a lost reply: answer what the first call decided
  if rec.attempts == tonumber(ARGV[6]) and rec.state == 'failed' then return {'failed', raw} end
  if rec.attempts == tonumber(ARGV[6]) and rec.state == 'queued' then return {'retry', raw} end
  return {'stale'}
end
table.insert(rec.errors, ARGV[4])
rec.error = ARGV[4]
local verdict = 'retry'
if rec.attempts >= tonumber(ARGV[5]) then
  verdict = 'failed'
  rec.state = 'failed'
  rec.finished = tonumber(ARGV[3])
else
  rec.state = 'queued'
end
raw = cjson.encode(rec)
redis.call('HSET', KEYS[2], ARGV[2], raw)
redis.call('HINCRBY', KEYS[1], 'version', 1)
return {verdict, raw}
"""

_CANCEL = """
-- KEYS: job, tasks. Marks the job cancelled; returns the Celery ids of running stages.
if redis.call('EXISTS', KEYS[1]) == 0 then return {} end
redis.call('HSET', KEYS[1], 'cancelled', '1')
local running = {}
local all = redis.call('HGETALL', KEYS[2])
for i = 1, #all, 2 do
  local rec = cjson.decode(all[i + 1])
  if rec.state == 'running' or rec.state == 'queued' or rec.state == 'ready' then
    if rec.state == 'running' and rec.task_id ~= cjson.null then table.insert(running, rec.task_id) end
    rec.state = 'pending'
    redis.call('HSET', KEYS[2], all[i], cjson.encode(rec))
  end
end
redis.call('HINCRBY', KEYS[1], 'version', 1)
return running
"""


@dataclass(frozen=True)
class Verdict:
    """What a script decided: `status`, the stage's record after it, and the stage
    instances this caller must now publish."""

    status: str
    record: TaskRecord | None = None
    publish: tuple[TaskKey, ...] = ()


def connect(url: str) -> redis.Redis:
    """A client that rides out a Redis restart of up to about a minute: every command
    is retried with backoff on connection errors (the scripts are safe to repeat)."""
    return redis.Redis.from_url(
        url, decode_responses=True, socket_timeout=15, socket_connect_timeout=5, health_check_interval=15,
        retry=Retry(ExponentialBackoff(cap=2.0, base=0.05), retries=40),
        retry_on_error=[redis.ConnectionError, redis.TimeoutError],
    )


def unreachable(url: str, timeout_s: float = 1.0) -> str | None:
    """Why Redis at `url` does not answer a ping within `timeout_s`, or None if it
    does: a client of its own, for checks that must answer fast rather than ride out
    an outage as `connect`'s do."""
    try:
        client = redis.Redis.from_url(url, socket_timeout=timeout_s, socket_connect_timeout=timeout_s)
    except ValueError as error:  # not a redis:// URL at all
        return str(error)
    try:
        client.ping()
    except redis.RedisError as error:
        return str(error)
    finally:
        client.close()
    return None


class Ledger:
    def __init__(self, client: redis.Redis):
        self.redis = client

    @cached_property
    def _scripts(self):
        return {name: self.redis.register_script(source) for name, source in (
            ("init", _INIT), ("begin", _BEGIN), ("finish", _FINISH), ("mark_sent", _MARK_SENT),
            ("fail", _FAIL_ATTEMPT), ("cancel", _CANCEL))}

    def init_job(self, job_id: str, gen: str, root: str, priority: int, owner: str,
                 records: dict[TaskKey, TaskRecord], remaining: dict[TaskKey, int]) -> None:
        argv: list = [job_id, gen, root, priority, owner]
        for key, record in records.items():
            argv += [str(key), record.model_dump_json(), remaining.get(key, -1)]
        self._scripts["init"](keys=[job_key(job_id), tasks_key(job_id), remaining_key(job_id)], args=argv)

    def begin(self, job_id: str, gen: str, key: TaskKey, worker: str, pid: int, task_id: str, max_attempts: int,
              dependents: tuple[TaskKey, ...]) -> Verdict:
        reply = self._scripts["begin"](keys=[job_key(job_id), tasks_key(job_id)],
                                       args=[gen, str(key), _now(), worker, pid, task_id, max_attempts,
                                             *map(str, dependents)])
        status = reply[0]
        if status == "done":
            return Verdict(status, publish=tuple(map(TaskKey.parse, reply[1:])))
        return Verdict(status, TaskRecord.model_validate_json(reply[1]) if len(reply) > 1 else None)

    def finish(self, job_id: str, gen: str, key: TaskKey, seconds: float | None, dependents: tuple[TaskKey, ...],
               finished: float | None = None) -> Verdict:
        """`seconds` None: the outputs were there already, nothing ran."""
        reply = self._scripts["finish"](keys=[job_key(job_id), tasks_key(job_id), remaining_key(job_id)],
                                        args=[gen, str(key), _now(finished),
                                              seconds or 0.0, int(seconds is not None), *map(str, dependents)])
        if reply[0] == "stale":
            return Verdict("stale")
        return Verdict(reply[0], TaskRecord.model_validate_json(reply[1]), tuple(map(TaskKey.parse, reply[2:])))

    def mark_sent(self, job_id: str, gen: str, keys: list[TaskKey]) -> None:
        if keys:
            self._scripts["mark_sent"](keys=[job_key(job_id), tasks_key(job_id)], args=[gen, *map(str, keys)])

    def fail_attempt(self, job_id: str, gen: str, key: TaskKey, error: str, max_attempts: int, attempt: int) -> Verdict:
        reply = self._scripts["fail"](keys=[job_key(job_id), tasks_key(job_id)],
                                      args=[gen, str(key), _now(), error, max_attempts, attempt])
        return Verdict(reply[0], TaskRecord.model_validate_json(reply[1]) if len(reply) > 1 else None)

    def cancel(self, job_id: str) -> list[str]:
        return list(self._scripts["cancel"](keys=[job_key(job_id), tasks_key(job_id)]))

    def standing(self, job_id: str) -> tuple[bool, bool]:
        """(whether Redis holds the job, whether it is cancelled)"""
        gen, cancelled = self.redis.hmget(job_key(job_id), "gen", "cancelled")
        return gen is not None, cancelled == "1"

    def read(self, job_id: str) -> tuple[dict[str, str], dict[TaskKey, TaskRecord]] | None:
        """The job's hash and its records, or None when Redis holds nothing of it."""
        with self.redis.pipeline(transaction=True) as pipe:
            pipe.hgetall(job_key(job_id))
            pipe.hgetall(tasks_key(job_id))
            meta, raw = pipe.execute()
        if not meta or "gen" not in meta:
            return None
        return meta, {TaskKey.parse(name): TaskRecord.model_validate_json(value) for name, value in raw.items()}

    def record(self, job_id: str, key: TaskKey) -> TaskRecord | None:
        """One stage instance's record (one HGET), or None when Redis has none."""
        value = self.redis.hget(tasks_key(job_id), str(key))
        return None if value is None else TaskRecord.model_validate_json(value)

    def version(self, job_id: str) -> int | None:
        value = self.redis.hget(job_key(job_id), "version")
        return int(value) if value is not None else None

    def forget(self, job_id: str) -> None:
        self.redis.delete(job_key(job_id), tasks_key(job_id), remaining_key(job_id))

    def count(self, stage: str, outcome: str) -> None:
        self.redis.hincrby(METRIC_TASKS, f"{stage}:{outcome}", 1)

    def observe(self, stage: str, seconds: float) -> None:
        """One stage duration into a Prometheus-style histogram (cumulative buckets)."""
        with self.redis.pipeline(transaction=False) as pipe:
            for bound in DURATION_BUCKETS:
                if seconds <= bound:
                    pipe.hincrby(METRIC_DURATIONS, f"{stage}:le:{bound}", 1)
            pipe.hincrby(METRIC_DURATIONS, f"{stage}:count", 1)
            pipe.hincrbyfloat(METRIC_DURATIONS, f"{stage}:sum", seconds)
            pipe.execute()

    def metrics(self) -> tuple[dict[str, int], dict[str, float]]:
        with self.redis.pipeline(transaction=False) as pipe:
            pipe.hgetall(METRIC_TASKS)
            pipe.hgetall(METRIC_DURATIONS)
            tasks, durations = pipe.execute()
        return {k: int(v) for k, v in tasks.items()}, {k: float(v) for k, v in durations.items()}


def _now(at: float | None = None) -> str:
    return repr(now() if at is None else at)
