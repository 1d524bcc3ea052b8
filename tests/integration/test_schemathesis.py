"""Schemathesis against the live API's OpenAPI schema: whatever it generates, the
API answers with no 5xx. The API under fuzz has its own store and Redis database,
tiny limits and no workers, so the jobs it accepts just wait in their queue.

The cases come from each operation's Hypothesis strategy (schemathesis' pytest
fixture loader does not work with pytest 9); every operation gets EXAMPLES cases."""
from __future__ import annotations

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings

pytestmark = pytest.mark.integration

EXAMPLES = 25


@pytest.fixture(scope="module")
def fuzz_api(start_api):
    return start_api("fuzz-api", redis_db=1, resolution=16, spp=2, frames=2, upload_bytes=64 * 1024)


def test_no_server_errors(fuzz_api, tokens):
    schema = schemathesis.openapi.from_url(f"{fuzz_api.url}/api/v1/openapi.json")
    headers = {"Authorization": f"Bearer {tokens['alice']}"}
    # One real job, so the per-job routes are fuzzed past their 404 too (not the
    # event stream: with no workers the job never ends, and neither would it).
    created = httpx.post(f"{fuzz_api.url}/api/v1/jobs", headers=headers, timeout=60, json={
        "scene": "builtin:cornell-glass", "frames": "0:2", "spp": 1, "resolution": [8, 8]})
    assert created.status_code == 201, created.text
    real_id = created.json()["id"]
    operations = [result.ok() for result in schema.get_all_operations()]
    operations.sort(key=lambda operation: operation.method.upper() == "DELETE")  # the real job goes last
    assert len(operations) >= 10
    seen: dict[str, set[int]] = {}
    labels = {f"{operation.method.upper()} {operation.path}" for operation in operations}

    for operation in operations:
        label = f"{operation.method.upper()} {operation.path}"

        @given(case=operation.as_strategy())
        @settings(max_examples=EXAMPLES, deadline=None, database=None, suppress_health_check=list(HealthCheck))
        def no_5xx(case):
            if case.path_parameters and "job_id" in case.path_parameters and not operation.path.endswith("/events"):
                case.path_parameters["job_id"] = real_id
            response = case.call(base_url=fuzz_api.url, headers=headers, timeout=60)
            seen.setdefault(label, set()).add(response.status_code)
            assert response.status_code < 500, (
                f"{case.method} {case.formatted_path}: {response.status_code} {response.text[:800]}")

        no_5xx()
    # every operation was called, and the fuzzing got a job past the auth and validation layers
    assert set(seen) == labels, labels - set(seen)
    assert any(200 <= code < 300 for codes in seen.values() for code in codes), seen
