"""Farm commands: `run` and `demo` (a whole job, in-process or on the farm), `warm-up`
(the kernels compiled ahead of a worker's first job), `serve` (the API), `worker` (a
Celery worker), `submit` (REST client), `bench farm`."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from pathfarm.commands.options import (
    AnimationOption,
    FilterOption,
    FramesOption,
    HeightOption,
    OutOption,
    SceneArgument,
    SppOption,
    WidthOption,
    fail,
    job_spec_from_options,
    progress_bar,
    progress_steps,
)

DEMO_SCENE = "builtin:cornell-glass"
DEMO_FRAMES = "0:12"
DEMO_SPP = 16
DEMO_RESOLUTION = (240, 180)


def _print_outputs(root: Path, frames: range) -> None:
    from services.store.layout import JobLayout

    layout = JobLayout(root)
    typer.echo(f"frames:        {layout.render(frames.start).parent}/ {layout.filtered(frames.start).parent}/")
    for path in (layout.contact_sheet, layout.animation_mp4, layout.report):
        if path.exists():
            typer.echo(f"{path.stem + ':':<14} {path}")


def run_pipeline(scene: str, spec, out: Path) -> None:
    """Create the job in `out` and run it to the end with a progress bar; in-process
    unless PATHFARM_REDIS_URL names a farm, whose workers then do the work."""
    from services.pipeline.jobs import JobError, create_job
    from services.settings import get_settings

    redis_url = get_settings().redis_url
    if redis_url:  # asked before the job folder is made, and without a minute of retries
        from workers.ledger import unreachable

        problem = unreachable(redis_url, timeout_s=3.0)
        if problem is not None:
            raise fail(f"the farm's Redis at {redis_url} does not answer ({problem}); start it, or unset "
                       "PATHFARM_REDIS_URL to run in-process")
    try:
        job = create_job(spec, scene, root=out, owner="cli")
    except JobError as error:
        raise fail(f"{error.field}: {error}") from None
    if redis_url:
        state = _run_on_farm(job)
    else:
        state = _run_in_process(job)
    if state != "done":
        typer.secho(f"job {job.id} {state}; logs in {job.layout.logs_dir}", err=True, fg=typer.colors.RED)
        raise typer.Exit(1)
    _print_outputs(job.layout.root, job.spec.frame_range)


def _run_in_process(job) -> str:
    from services.pipeline.executor import run_job
    from services.pipeline.graph import StageGraph

    total = len(StageGraph.for_spec(job.spec))
    with progress_bar() as bar:
        task = bar.add_task(f"job {job.id}", total=total, last="")

        def on_event(event):
            note = f"{event.key} {event.state}" + (f": {event.error}" if event.error else "")
            bar.update(task, completed=event.done, last=note)

        result = run_job(job.layout, job.spec, progress=on_event)
    for key, record in result.records.items():
        if record.state == "failed":
            typer.secho(f"{key} failed after {record.attempts} attempts: {record.error}", err=True, fg=typer.colors.RED)
    return result.state


def _run_on_farm(job) -> str:
    from workers import scheduler

    scheduler.submit(job)
    with progress_bar() as bar:
        task = bar.add_task(f"job {job.id} (farm)", total=None, last="")
        for status in scheduler.watch(job):
            bar.update(task, total=status["total"], completed=status["done"], last=status["state"])
    return status["state"]


def _submit_over_http(scene: str, spec, api: str, token: str, wait: bool) -> None:
    """POST the job (JSON for builtin:NAME, multipart for a file), then follow its
    SSE stream with a progress bar and print where the results are."""
    import json
    import tempfile

    import httpx

    from services.scene.bundle import BUILTIN_PREFIX

    base = api.rstrip("/")
    headers = {"Authorization": f"Bearer {token}"}
    with httpx.Client(base_url=base, headers=headers, timeout=httpx.Timeout(30.0, read=None)) as client:
        try:
            if scene.startswith(BUILTIN_PREFIX):
                response = client.post("/api/v1/jobs", json=spec.model_dump(mode="json", exclude_none=True))
            else:
                path = Path(scene)
                if path.is_dir() or not path.exists():
                    raise fail(f"scene {scene!r} is not an .xml or .zip file")
                body = spec.model_dump(mode="json", exclude_none=True, exclude={"scene"})
                with tempfile.TemporaryDirectory() as tmp:
                    upload = _bundle_for_upload(path, Path(tmp))
                    with upload.open("rb") as handle:
                        response = client.post("/api/v1/jobs", files={"bundle": (upload.name, handle)},
                                               data={"spec": json.dumps(body)})
        except httpx.HTTPError as error:
            raise fail(f"cannot reach {base}: {error}") from None
        if response.status_code != 201:
            raise fail(f"{response.status_code}: {_detail(response)}")
        created = response.json()
        job_id = created["id"]
        typer.echo(f"job {job_id} {created['status']}: {base}{created['links']['self']}")
        if not wait:
            return
        try:
            final = _follow(client, created["links"]["events"], job_id)
        except httpx.HTTPError as error:
            raise fail(f"lost {base} while following job {job_id} ({error}); the job goes on: "
                       f"{base}{created['links']['self']}") from None
        if final["state"] != "done":
            for error in final.get("errors", []):
                typer.secho(f"{error['task']} failed after {error['attempts']} attempts: {error['error']}", err=True,
                            fg=typer.colors.RED)
            typer.secho(f"job {job_id} {final['state']}", err=True, fg=typer.colors.RED)
            raise typer.Exit(1)
        typer.echo(f"report:        {base}{created['links']['report']}")
        frames = created["links"]["frames"]
        for t in range(*final["frame_range"]):
            typer.echo(f"frame {t:<7} {base}{frames.format(t=t, name='filtered.exr')}  "
                       f"{base}{frames.format(t=t, name='preview.png')}")


def _bundle_for_upload(path: Path, tmp: Path) -> Path:
    """A .zip goes as is; an .xml goes zipped with the files it references."""
    import zipfile

    if path.suffix.lower() == ".zip":
        return path
    from services.scene.bundle import SceneError, check_references

    try:
        document = check_references(path, path.parent)
    except SceneError as error:
        raise fail(str(error)) from None
    if not document.files:
        return path
    archive = tmp / f"{path.stem}.zip"
    with zipfile.ZipFile(archive, "w", zipfile.ZIP_DEFLATED) as bundle:
        bundle.write(document.xml_path, document.xml_path.name)
        for file in document.files:
            bundle.write(file, str(file.relative_to(document.bundle_root)))
    return archive


def _detail(response) -> str:
    try:
        return response.json().get("detail", response.text)
    except ValueError:
        return response.text


def _follow(client, events_path: str, job_id: str) -> dict:
    """Read the SSE stream to its `end` event, feeding a progress bar."""
    import json

    final = None
    with progress_bar() as bar:
        task = bar.add_task(f"job {job_id}", total=None, last="")
        with client.stream("GET", events_path) as stream:
            if stream.status_code != 200:
                raise fail(f"{stream.status_code} following job {job_id}")
            event = None
            for line in stream.iter_lines():
                if line.startswith("event:"):
                    event = line[6:].strip()
                elif line.startswith("data:"):
                    data = json.loads(line[5:])
                    if "total" in data:
                        bar.update(task, total=data["total"], completed=data["done"], last=data["state"])
                    if event == "end":
                        final = data
                        break
    if final is None:
        raise fail(f"the event stream of job {job_id} ended early")
    return final


def register(app: typer.Typer, bench: typer.Typer) -> None:
    @app.command()
    def run(
        scene: str = SceneArgument,
        animation: Optional[Path] = AnimationOption,
        frames: Optional[str] = FramesOption,
        spp: int = SppOption,
        width: Optional[int] = WidthOption,
        height: Optional[int] = HeightOption,
        filter_method: str = FilterOption,
        out: Path = OutOption,
    ):
        """Render, flow, filter and finalize a whole animation (DESIGN.md, "Stages")."""
        spec = job_spec_from_options(scene, animation, frames, spp, width, height, filter_method)
        run_pipeline(scene, spec, out)

    @app.command()
    def demo(out: Path = typer.Option(Path("out/demo"), "--out", help="the job folder")):
        """A built-in animated scene through the whole pipeline, in a few minutes on 2 cores."""
        spec = job_spec_from_options(DEMO_SCENE, None, DEMO_FRAMES, DEMO_SPP, *DEMO_RESOLUTION, "nlmeans")
        typer.echo(f"{DEMO_SCENE}, frames {DEMO_FRAMES}, {DEMO_RESOLUTION[0]}x{DEMO_RESOLUTION[1]}, {DEMO_SPP} spp -> {out}")
        run_pipeline(DEMO_SCENE, spec, out)

    @app.command("warm-up")
    def warm_up():
        """Compile the flow and filter kernels into numba's cache (NUMBA_CACHE_DIR where
        set), so that a new worker's first job does not spend a minute compiling them."""
        from services.pipeline.warmup import compile_kernels

        with progress_steps("warm-up: the stages on a tiny job", 1) as step_done:
            cache = compile_kernels()
            step_done("done")
        typer.echo(f"{len(cache.compiled)} kernels compiled, {len(cache.loaded)} read from numba's cache")
        for name in cache.compiled:
            typer.echo(f"compiled: {name}")

    @app.command()
    def serve(host: str = typer.Option("127.0.0.1", "--host"), port: int = typer.Option(8000, "--port"),
              workers: int = typer.Option(1, "--workers", min=1, help="uvicorn worker processes")):
        """The REST API (and the dashboard) on uvicorn."""
        import logging

        import uvicorn

        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
        uvicorn.run("api.app:create_app", factory=True, host=host, port=port, workers=workers,
                    log_level="info", access_log=False)

    @app.command()
    def worker(
        queues: str = typer.Option("post,render", "--queues",
                                   help="comma-separated, read in this order: post (flow/filter/finalize), render"),
        concurrency: int = typer.Option(1, "--concurrency", min=1,
                                        help="stage processes; a render already uses every core"),
        name: Optional[str] = typer.Option(None, "--name", help="Celery node name (default pathfarm-PID@host)"),
        loglevel: str = typer.Option("INFO", "--loglevel"),
    ):
        """A Celery worker of the farm."""
        import os

        from workers.celery_app import QUEUES, app as celery_app

        chosen = [q.strip() for q in queues.split(",") if q.strip()]
        unknown = sorted(set(chosen) - set(QUEUES))
        if unknown or not chosen:
            raise fail(f"--queues takes {', '.join(QUEUES)}; got {queues!r}")
        celery_app.worker_main([
            "worker", f"--queues={','.join(chosen)}", f"--concurrency={concurrency}", "--pool=prefork",
            f"--hostname={name or f'pathfarm-{os.getpid()}@%h'}", f"--loglevel={loglevel}",
            "--without-gossip", "--without-mingle", "--without-heartbeat",
        ])

    @app.command()
    def submit(
        scene: str = SceneArgument,
        animation: Optional[Path] = AnimationOption,
        frames: Optional[str] = FramesOption,
        spp: int = SppOption,
        width: Optional[int] = WidthOption,
        height: Optional[int] = HeightOption,
        filter_method: str = FilterOption,
        priority: int = typer.Option(0, "--priority", min=0, max=9, help="9 runs first"),
        api: str = typer.Option("http://127.0.0.1:8000", "--api", envvar="PATHFARM_API", help="the farm's base URL"),
        token: Optional[str] = typer.Option(None, "--token", envvar="PATHFARM_TOKEN", help="a Bearer token"),
        wait: bool = typer.Option(False, "--wait", help="follow the job to its end with a progress bar"),
    ):
        """Send a job to a farm over REST."""
        if token is None:
            raise fail("give --token (or set PATHFARM_TOKEN)")
        spec = job_spec_from_options(scene, animation, frames, spp, width, height, filter_method)
        _submit_over_http(scene, spec.model_copy(update={"priority": priority}), api, token, wait)

    @bench.command("farm")
    def bench_farm(
        out: Path = typer.Option(Path("out/bench"), "--out"),
        scene: str = typer.Option("builtin:cornell-glass", "--scene"),
        frames: str = typer.Option("0:8", "--frames"),
        spp: int = typer.Option(8, "--spp", min=1),
        width: int = typer.Option(128, "--width", min=1),
        height: int = typer.Option(96, "--height", min=1),
        workers: int = typer.Option(2, "--workers", min=1),
        repeats: int = typer.Option(3, "--repeats", min=1),
        pollers: int = typer.Option(50, "--pollers", min=1),
        poll_interval: float = typer.Option(1.0, "--poll-interval", min=0.0, help="seconds between one poller's GETs"),
    ):
        """The same job on Celery + Redis vs in-process, dispatch latency, GET /jobs/{id} under pollers."""
        from workers.bench import FarmBenchConfig, run_farm_bench

        config = FarmBenchConfig(scene=scene, frames=frames, spp=spp, resolution=(width, height), workers=workers,
                                 repeats=repeats, pollers=pollers, poll_interval_s=poll_interval)
        output = run_farm_bench(config, out, log=typer.echo)
        typer.echo(output.markdown)
        typer.echo(f"wrote {output.json_path} and {output.markdown_path}")
