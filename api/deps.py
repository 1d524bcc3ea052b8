"""Who is asking: a Bearer token (`Authorization: Bearer <token>`) or the HttpOnly
cookie `pathfarm_token` the dashboard's sign-in form sets, mapped to its owner by
PATHFARM_TOKENS. A token sees and acts on its owner's jobs only."""
from __future__ import annotations

import hmac

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import APIKeyCookie, HTTPAuthorizationCredentials, HTTPBearer

from api.cache import BoundedCache
from services.pipeline.jobs import Job, find_job
from services.settings import get_settings

COOKIE_NAME = "pathfarm_token"
CACHED_JOBS = 4096

bearer_scheme = HTTPBearer(auto_error=False, description="a token of PATHFARM_TOKENS")
cookie_scheme = APIKeyCookie(name=COOKIE_NAME, auto_error=False, description="set by the dashboard's sign-in form")


def owner_for_token(token: str | None) -> str | None:
    """The owner of `token`, compared in constant time against every configured token."""
    if not token:
        return None
    found = None
    for known, owner in get_settings().token_owners.items():
        if hmac.compare_digest(known.encode(), token.encode()):
            found = owner
    return found


def owner_from_request(request: Request) -> str | None:
    """The signed-in owner from the Authorization header or the cookie, or None. The
    dashboard reuses this for its pages."""
    header = request.headers.get("authorization", "")
    scheme, _, token = header.partition(" ")
    if scheme.lower() == "bearer" and token.strip():
        return owner_for_token(token.strip())
    return owner_for_token(request.cookies.get(COOKIE_NAME))


async def current_owner(
    request: Request,
    _bearer: HTTPAuthorizationCredentials | None = Depends(bearer_scheme),
    _cookie: str | None = Depends(cookie_scheme),
) -> str:
    """Dependency: the owner, or 401. (The two schemes are declared so OpenAPI shows
    both ways in; the check itself is owner_from_request.)"""
    owner = owner_from_request(request)
    if owner is None:
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "a valid Bearer token (or pathfarm_token cookie) is required",
                            headers={"WWW-Authenticate": "Bearer"})
    return owner


_jobs: BoundedCache[str, Job] = BoundedCache(CACHED_JOBS)


def find_job_cached(job_id: str) -> Job | None:
    """find_job, remembering the job (its owner and spec never change) for as long as
    its folder is there."""
    job = _jobs.get(job_id)
    if job is not None and job.layout.meta.exists():
        return job
    _jobs.pop(job_id)
    job = find_job(job_id)
    if job is not None:
        _jobs.put(job_id, job)
    return job


async def owned_job(job_id: str, owner: str = Depends(current_owner)) -> Job:
    """Dependency: the caller's job, or 404 (also for another owner's job: its
    existence is not the caller's business)."""
    job = find_job_cached(job_id)
    if job is None or job.owner != owner:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no job {job_id}")
    return job
