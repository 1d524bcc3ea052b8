"""The dashboard as a person uses it, in real headless Chromium against a real farm
(redis-server, a `pathfarm worker`, uvicorn): sign in, submit a small job with the form,
watch its frames × stages grid turn done over SSE without a reload, see the previews
(noisy vs filtered), the animation, the report, a stage's log and the worker; cancel and
retry from the buttons; no other owner's job in sight. Screenshots at 1280x800 and at
400 px wide go to test-artifacts/browser/."""
from __future__ import annotations

import json

import httpx
import pytest

from services.store.layout import JobLayout
from tests.integration.conftest import TOKENS

pytestmark = [pytest.mark.browser, pytest.mark.integration, pytest.mark.timeout(900)]

JOB_TIMEOUT_MS = 600_000
WIDE = {"width": 1280, "height": 800}
NARROW = {"width": 400, "height": 860}

# Installed before the job page's own script runs: remembers every state a grid cell
# was repainted to. Init scripts run again in every document, reloads included, so the
# marker that the page was never reloaded is set by the test once the page is there.
WATCH_GRID = """
window.__repaints = [];
document.addEventListener('DOMContentLoaded', () => {
  new MutationObserver(changes => {
    for (const change of changes) {
      const cell = change.target;
      if (cell.dataset && cell.dataset.task) window.__repaints.push(cell.dataset.task + '=' + cell.className);
    }
  }).observe(document.getElementById('grid'), {subtree: true, attributes: true, attributeFilter: ['class']});
});
"""

ALL_CELLS_DONE = """() => {
  const cells = [...document.querySelectorAll('#grid [data-task]')];
  return cells.length > 0 && cells.every(cell => cell.classList.contains('state-done'));
}"""

PREVIEWS_LOADED = """(count) => {
  const images = [...document.querySelectorAll('#previews img')];
  return images.length === count && images.every(image => image.complete && image.naturalWidth > 0);
}"""


def sign_in(page, token: str) -> None:
    page.goto("/")
    page.fill("#token", token)
    page.click("button[type=submit]")
    page.wait_for_selector("[data-owner]")


def submit_new_job(page, scene: str, spp: int, size: tuple[int, int], frames: str | None = None) -> None:
    """Fill the new-job form, submit it, and wait for the job's page."""
    page.select_option("#scene", scene)
    if frames is not None:
        page.fill("#frames", frames)
    page.fill("#spp", str(spp))
    page.fill("#width", str(size[0]))
    page.fill("#height", str(size[1]))
    page.click("#new-job button[type=submit]")
    page.wait_for_url("**/jobs/*")


@pytest.fixture
def wide_page(chromium, dashboard_farm):
    context = chromium.new_context(viewport=WIDE, base_url=dashboard_farm.api.url)
    page = context.new_page()
    yield page
    context.close()


def test_an_unknown_token_is_refused(wide_page, artifacts):
    response = wide_page.goto("/")
    assert response.status == 200
    assert wide_page.locator("h1").inner_text() == "Sign in"
    wide_page.screenshot(path=str(artifacts / "signin-1280.png"))
    wide_page.fill("#token", "not-a-token")
    with wide_page.expect_response(lambda r: r.url.endswith("/signin")) as answer:
        wide_page.click("button[type=submit]")
    assert answer.value.status == 401
    assert "does not know that token" in wide_page.locator("[role=alert]").inner_text()
    assert wide_page.context.cookies() == []


def test_submit_watch_done_live_and_look_at_everything(wide_page, dashboard_farm, artifacts):
    page = wide_page
    sign_in(page, TOKENS["alice"])
    cookie = next(c for c in page.context.cookies() if c["name"] == "pathfarm_token")
    assert cookie["httpOnly"] and cookie["sameSite"] == "Strict"
    assert "pathfarm_token" not in page.evaluate("document.cookie")  # no script can read it

    page.add_init_script(WATCH_GRID)
    submit_new_job(page, "builtin:cornell-glass", spp=2, size=(32, 24), frames="0:4")
    job_id = page.url.rsplit("/", 1)[1]
    page.wait_for_selector("#grid")
    page.evaluate("window.__sameDocument = true")  # a reload would lose it
    cells = page.locator("#grid [data-task]")
    assert cells.count() == 4 + 3 + 4 + 1  # render ×4, flow ×3 (none out of the last frame), filter ×4, finalize
    initially_done = page.locator("#grid [data-task].state-done").count()
    assert initially_done < cells.count()
    page.screenshot(path=str(artifacts / "job-running-1280.png"), full_page=True)

    page.wait_for_function(ALL_CELLS_DONE, timeout=JOB_TIMEOUT_MS)
    assert page.evaluate("window.__sameDocument") is True  # the page was never reloaded
    repaints = page.evaluate("window.__repaints")
    assert any(entry.endswith("state-done") for entry in repaints), repaints
    assert page.locator("[data-field=state]").inner_text() == "done"
    assert page.locator("[data-field=progress]").inner_text() == "12 / 12 stages"

    # noisy input and filtered output of every frame, at the render's own size
    page.wait_for_function(PREVIEWS_LOADED, arg=8, timeout=60_000)
    widths = page.eval_on_selector_all("#previews img", "images => images.map(image => image.naturalWidth)")
    assert widths == [32] * 8
    assert page.locator("#previews img[alt$='noisy input']").count() == 4
    assert page.locator("#previews img[alt$='filtered']").count() == 4
    page.wait_for_function("() => { const i = document.querySelector('#animation img.contact');"
                           " return i && i.complete && i.naturalWidth > 0; }", timeout=30_000)
    assert page.locator("#animation video").count() == 1  # the host worker has ffmpeg
    page.wait_for_function("() => { const v = document.querySelector('#animation video');"
                           " return v.readyState >= 1 || v.error !== null; }", timeout=30_000)
    video = page.eval_on_selector("#animation video", "v => [v.error && v.error.message, v.videoWidth, v.duration]")
    assert video[0] is None and video[1] == 32 and video[2] > 0, video  # the MP4 plays in Chromium

    report = page.locator("#report")
    assert "Components modelled" in report.inner_text()
    assert report.locator("code", has_text="diffuse_direct").count() >= 1
    assert report.locator("td code", has_text="EDL").count() >= 1  # its light-path expression
    timing_stages = report.locator("table.numbers tbody tr td:first-child").all_inner_texts()
    assert timing_stages[:4] == ["render", "flow", "filter", "finalize"]

    # a stage's details and log
    page.click("[data-task='render:2']")
    detail = page.locator("#stage-detail")
    assert detail.locator("[data-detail=state]").inner_text() == "done"
    assert detail.locator("[data-detail=attempts]").inner_text() == "1"
    page.click("[data-action=log]")
    page.wait_for_function("() => document.querySelector('[data-detail=log]').textContent.includes('render:2')")

    # the worker that ran it, seen in the last minute, idle now that the job is done
    worker_name = dashboard_farm.workers.alive()[0]
    worker = page.locator("#workers li.worker", has=page.locator(f"code:text-is('{worker_name}')"))
    worker.wait_for(timeout=60_000)
    page.wait_for_function("""(name) => [...document.querySelectorAll('#workers li.worker')].some(li =>
        li.querySelector('code').textContent === name && li.querySelector('.worker-doing').textContent.trim() === 'idle')""",
                           arg=worker_name, timeout=60_000)

    page.screenshot(path=str(artifacts / "job-done-1280.png"), full_page=True)
    page.goto("/")
    page.wait_for_selector(f"#jobs tr[data-job='{job_id}'] .badge.state-done")
    page.wait_for_selector(f"#workers code:text('{worker_name}')", timeout=60_000)
    page.screenshot(path=str(artifacts / "jobs-1280.png"), full_page=True)

    # narrow screen: everything fits the width (the grid scrolls inside its own box)
    page.set_viewport_size(NARROW)
    page.goto("/")
    page.wait_for_selector(f"#jobs tr[data-job='{job_id}']")
    assert page.evaluate("document.documentElement.scrollWidth") <= NARROW["width"]
    page.screenshot(path=str(artifacts / "jobs-400.png"), full_page=True)
    page.goto(f"/jobs/{job_id}")
    page.wait_for_function(PREVIEWS_LOADED, arg=8, timeout=60_000)
    assert page.evaluate("document.documentElement.scrollWidth") <= NARROW["width"]
    page.screenshot(path=str(artifacts / "job-done-400.png"), full_page=True)


def test_cancel_and_retry_buttons(wide_page, dashboard_farm, artifacts):
    page = wide_page
    sign_in(page, TOKENS["alice"])
    created = page.request.post("/api/v1/jobs", data={"scene": "builtin:cornell-glass", "frames": "0:3", "spp": 2,
                                                      "resolution": [32, 24]})
    assert created.status == 201, created.text()
    job_id = created.json()["id"]
    page.goto(f"/jobs/{job_id}")
    page.click("[data-action=cancel]")
    page.wait_for_selector("[data-field=state]:text('cancelled')")
    assert page.locator("[data-action=cancel]").is_disabled()
    assert page.locator("[data-action=retry]").is_enabled()
    # a double click sends one POST: a second one's 409 would show as an error
    retries = []
    page.on("request", lambda request: retries.append(request.url) if request.url.endswith("/retry") else None)
    page.dblclick("[data-action=retry]")
    page.wait_for_function(ALL_CELLS_DONE, timeout=JOB_TIMEOUT_MS)
    assert page.locator("[data-field=state]").inner_text() == "done"
    assert page.locator("[data-action=retry]").is_disabled()
    assert len(retries) == 1, retries
    assert page.locator(".action-error").is_hidden(), page.locator(".action-error").inner_text()


def test_a_cancelled_jobs_page_follows_a_retry_made_elsewhere(wide_page, dashboard_farm):
    page = wide_page
    sign_in(page, TOKENS["alice"])
    created = page.request.post("/api/v1/jobs", data={"scene": "builtin:cornell-glass", "frames": "0:2", "spp": 1,
                                                      "resolution": [16, 12]})
    job = created.json()
    assert page.request.post(job["links"]["cancel"]).ok
    page.goto(f"/jobs/{job['id']}")
    page.wait_for_selector("[data-field=state]:text('cancelled')")
    assert page.request.post(job["links"]["retry"]).ok  # through the API, not this page's button
    page.wait_for_function(ALL_CELLS_DONE, timeout=JOB_TIMEOUT_MS)
    assert page.locator("[data-field=state]").inner_text() == "done"


def test_an_animation_file_goes_with_the_new_job(wide_page, dashboard_farm, tmp_path):
    page = wide_page
    sign_in(page, TOKENS["alice"])
    (tmp_path / "broken.json").write_text("{frames: 2")
    page.set_input_files("#animation", str(tmp_path / "broken.json"))
    page.click("#new-job button[type=submit]")
    page.wait_for_selector(".form-error:text('The animation file broken.json is not JSON')")  # read asynchronously
    animation = {"frames": 2, "tracks": [{"target": "sensor", "keys": [{"frame": 0}, {"frame": 1, "translate": [0.1, 0, 0]}]}]}
    (tmp_path / "pan.json").write_text(json.dumps(animation))
    page.set_input_files("#animation", str(tmp_path / "pan.json"))
    submit_new_job(page, "builtin:diffuse-box", spp=1, size=(16, 12))
    status = page.request.get(f"/api/v1/jobs/{page.url.rsplit('/', 1)[1]}").json()
    assert status["spec"]["animation"]["frames"] == 2 and status["frame_range"] == [0, 2]
    page.wait_for_function(ALL_CELLS_DONE, timeout=JOB_TIMEOUT_MS)


def test_a_frames_noisy_preview_shows_once_it_is_rendered(wide_page, dashboard_farm):
    """The render stage writes the noisy preview; the panels are fetched again when a
    render finishes, not only when a filter does. Frame 0's flow is blocked, so no
    filter runs while the job is running and retrying it."""
    page = wide_page
    sign_in(page, TOKENS["alice"])
    submit_new_job(page, "builtin:cornell-glass", spp=2, size=(24, 18), frames="0:2")
    layout = JobLayout(dashboard_farm.store / page.url.rsplit("/", 1)[1])
    layout.flow(0).mkdir(parents=True)  # renaming the flow onto a folder fails
    page.wait_for_function("() => document.querySelector(\"#previews img[alt$='noisy input']\")"
                           " && document.querySelector('[data-field=state]').textContent === 'running'",
                           timeout=120_000)
    assert page.locator("#previews img[alt$='filtered']").count() == 0
    page.wait_for_selector("[data-field=state]:text('failed')", timeout=JOB_TIMEOUT_MS)
    layout.flow(0).rmdir()
    page.click("[data-action=retry]")
    page.wait_for_function(ALL_CELLS_DONE, timeout=JOB_TIMEOUT_MS)


def refuse_with_503(page, pattern: str, refusing) -> list[str]:
    """Answer the page's requests to `pattern` with a 503 (the farm's Redis away a
    moment) while `refusing(refused so far)` holds, and let them through after;
    returns the URLs refused."""
    refused: list[str] = []

    def answer(route):
        if refusing(refused):
            refused.append(route.request.url)
            route.fulfill(status=503, body="the farm's Redis does not answer")
        else:
            route.continue_()

    page.route(pattern, answer)
    return refused


def test_the_panels_come_though_fetching_them_failed_until_the_job_was_done(wide_page, dashboard_farm):
    """A panels fragment answered with a 503 is fetched again: at the job's last change
    no later event would bring another key."""
    page = wide_page
    sign_in(page, TOKENS["alice"])
    done = [False]
    refused = refuse_with_503(page, "**/dashboard/jobs/*/panels", lambda _: not done[0])
    submit_new_job(page, "builtin:diffuse-box", spp=1, size=(16, 12), frames="0:2")
    page.wait_for_function(ALL_CELLS_DONE, timeout=JOB_TIMEOUT_MS)
    assert refused, "the job's changes asked for its panels"
    assert page.locator("img.contact").count() == 0
    done[0] = True
    page.wait_for_selector("img.contact", timeout=15_000)
    page.unroute("**/dashboard/jobs/*/panels")


def test_a_job_page_whose_event_stream_was_refused_follows_the_job_again(wide_page, dashboard_farm):
    """An answer other than 200 closes an EventSource for good (a reconnect refused
    while the API restarts): the page asks the job itself and opens the stream anew."""
    page = wide_page
    sign_in(page, TOKENS["alice"])
    refused = refuse_with_503(page, "**/api/v1/jobs/*/events", lambda so_far: not so_far)
    submit_new_job(page, "builtin:diffuse-box", spp=1, size=(16, 12), frames="0:2")
    page.wait_for_function(ALL_CELLS_DONE, timeout=JOB_TIMEOUT_MS)
    assert refused and page.locator("[data-field=state]").inner_text() == "done"
    page.unroute("**/api/v1/jobs/*/events")


def test_a_failed_frame_shows_its_error_and_log_then_retry_finishes_it(wide_page, dashboard_farm, artifacts):
    page = wide_page
    sign_in(page, TOKENS["alice"])
    created = page.request.post("/api/v1/jobs", data={"scene": "builtin:cornell-glass", "frames": "0:3", "spp": 2,
                                                      "resolution": [32, 24]})
    assert created.status == 201, created.text()
    job_id = created.json()["id"]
    # A folder where frame 1's filtered EXR belongs: every attempt to rename onto it fails.
    blocker = JobLayout(dashboard_farm.store / job_id).filtered(1)
    blocker.mkdir(parents=True)
    page.goto(f"/jobs/{job_id}")
    page.wait_for_selector("[data-field=state]:text('failed')", timeout=JOB_TIMEOUT_MS)
    assert page.locator("[data-task='filter:1'].state-failed").count() == 1
    assert page.locator("[data-task='finalize'].state-pending").count() == 1
    errors = page.locator("#errors")
    errors.wait_for()
    assert "filter of frame 1" in errors.inner_text() and "failed after 3 attempts" in errors.inner_text()
    assert "Is a directory" in errors.locator(".error-text").inner_text()
    page.click("[data-task='filter:1']")
    assert "Is a directory" in page.locator("[data-detail=error]").inner_text()
    page.click("[data-action=log]")
    page.wait_for_function("() => (document.querySelector('[data-detail=log]').textContent.match(/=== filter:1 attempt/g)"
                           " || []).length === 3")
    page.screenshot(path=str(artifacts / "job-failed-1280.png"), full_page=True)

    blocker.rmdir()
    page.click("[data-action=retry]")
    page.wait_for_function(ALL_CELLS_DONE, timeout=JOB_TIMEOUT_MS)
    assert page.locator("[data-field=state]").inner_text() == "done"
    page.wait_for_selector("#errors", state="detached")


def test_another_owners_job_stays_out_of_sight(wide_page, dashboard_farm):
    bob = httpx.Client(base_url=f"{dashboard_farm.api.url}/api/v1", headers={"Authorization": f"Bearer {TOKENS['bob']}"}, timeout=30)
    created = bob.post("/jobs", json={"scene": "builtin:cornell-glass", "frames": "0:2", "spp": 1, "resolution": [16, 12]})
    assert created.status_code == 201, created.text
    bobs_job = created.json()["id"]
    bob.post(f"/jobs/{bobs_job}/cancel")  # nothing of it needs to run

    page = wide_page
    sign_in(page, TOKENS["alice"])
    page.wait_for_selector("#jobs")
    assert page.locator(f"#jobs tr[data-job='{bobs_job}']").count() == 0
    response = page.goto(f"/jobs/{bobs_job}")
    assert response.status == 404
    assert page.locator("h1").inner_text() == "No such job"
    assert page.request.get(f"/api/v1/jobs/{bobs_job}").status == 404
    assert page.request.get(f"/dashboard/jobs/{bobs_job}/panels").status == 404
    # bob sees his own job on his dashboard
    page.context.clear_cookies()
    sign_in(page, TOKENS["bob"])
    page.wait_for_selector(f"#jobs tr[data-job='{bobs_job}']")


def test_workers_panel_shows_a_new_worker_then_that_it_stopped_answering(wide_page, dashboard_farm):
    page = wide_page
    sign_in(page, TOKENS["alice"])
    name = dashboard_farm.workers.start()
    entry = page.locator("#workers li.worker", has=page.locator(f"code:text-is('{name}')"))
    entry.wait_for(timeout=60_000)
    assert "idle" in entry.inner_text()
    dashboard_farm.workers.kill(name)
    page.wait_for_function(
        """(name) => [...document.querySelectorAll('#workers li.worker')].some(li =>
             li.querySelector('code').textContent === name && li.textContent.includes('not answering'))""",
        arg=name, timeout=30_000)
    assert "last seen" in entry.inner_text()
    still_there = dashboard_farm.workers.alive()[0]
    assert "not answering" not in page.locator("#workers li.worker",
                                               has=page.locator(f"code:text-is('{still_there}')")).inner_text()
