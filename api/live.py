"""Job status for many pollers: the JSON of a job's status is built once per change
of its ledger version (every state change bumps it) and served from memory until the
next one, so fifty dashboards polling one job cost one Redis HGET each, not fifty
status builds. The version is read with an asyncio Redis client: a slow or absent
Redis delays that request, not the event loop."""
from __future__ import annotations

import redis.asyncio

from api.cache import BoundedCache
from workers.celery_app import redis_url
from workers.ledger import job_key

CACHED_JOBS = 1024


class LiveStatus:
    def __init__(self):
        self._client: redis.asyncio.Redis | None = None
        self._bodies: BoundedCache[str, tuple[str, bytes]] = BoundedCache(CACHED_JOBS)

    @property
    def client(self) -> redis.asyncio.Redis:
        if self._client is None:
            self._client = redis.asyncio.Redis.from_url(redis_url(), decode_responses=True, socket_timeout=5,
                                                        socket_connect_timeout=2)
        return self._client

    async def version(self, job_id: str) -> str | None:
        return await self.client.hget(job_key(job_id), "version")

    def cached(self, job_id: str, version: str | None) -> bytes | None:
        entry = self._bodies.get(job_id)
        if version is None or entry is None or entry[0] != version:
            return None
        return entry[1]

    def remember(self, job_id: str, version: str | None, body: bytes) -> None:
        """Keep `body` as the status at `version` (a body built after reading the
        version is at least that new; the next change replaces it)."""
        if version is None:
            return  # rebuilt from files: Redis may pick the job up any moment
        self._bodies.put(job_id, (version, body))

    def forget(self, job_id: str) -> None:
        self._bodies.pop(job_id)

    async def close(self) -> None:
        if self._client is not None:
            await self._client.aclose()
            self._client = None
