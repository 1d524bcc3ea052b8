"""`pathfarm render`: the render stage alone, frame by frame, with a progress bar;
and `pathfarm bench render`."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from pathfarm.commands.options import (
    AnimationOption,
    FramesOption,
    HeightOption,
    OutOption,
    SceneArgument,
    SppOption,
    WidthOption,
    fail,
    job_spec_from_options,
    output_folder,
    progress_steps,
)


def render(
    scene: str = SceneArgument,
    animation: Optional[Path] = AnimationOption,
    frames: Optional[str] = FramesOption,
    spp: int = SppOption,
    width: Optional[int] = WidthOption,
    height: Optional[int] = HeightOption,
    out: Path = OutOption,
) -> None:
    """Render the frames of SCENE to DIR/render/TTTT.exr (multi-layer OpenEXR)."""
    from services.pipeline.jobs import JobError, create_job
    from services.render.stage import render_frame
    from services.scene.bundle import SceneError

    spec = job_spec_from_options(scene, animation, frames, spp, width, height)
    try:
        job = create_job(spec, scene, root=out, owner="cli")
    except JobError as error:
        raise fail(f"{error.field}: {error}") from None
    with progress_steps("render", len(job.spec.frame_range)) as step_done:
        for t in job.spec.frame_range:
            try:
                path = render_frame(job.layout, job.spec, t)
            except (SceneError, ValueError) as error:
                raise fail(f"frame {t}: {error}") from None
            step_done(str(path.relative_to(job.layout.root)))
    typer.echo(f"frames: {job.layout.render(job.spec.frame_range.start).parent}/")


def bench_render(
    scene: str = typer.Option("builtin:cornell-glass", "--scene", help="SCENE to measure (default has glass and metal)"),
    spp: int = typer.Option(16, "--spp", min=1),
    width: int = typer.Option(320, "--width", min=1),
    height: int = typer.Option(240, "--height", min=1),
    repeats: int = typer.Option(5, "--repeats", min=1, help="alternating warm renders per integrator"),
    out: Path = typer.Option(Path("out/bench"), "--out"),
) -> None:
    """Mitsuba's `path` vs the FSM integrator on the same scene, warm, alternating."""
    from services.render.benchmark import run_render_benchmark

    try:
        with progress_steps("bench render", 3 + repeats) as step_done:
            result = run_render_benchmark(scene, spp=spp, resolution=(width, height), repeats=repeats,
                                          out=output_folder(out), progress=step_done)
    except ValueError as error:  # SceneError among them: an unknown or broken scene
        raise fail(str(error)) from None
    typer.echo(result.markdown)
    typer.echo(f"wrote {result.json_path} and {result.markdown_path}")


def register(app: typer.Typer, bench: typer.Typer) -> None:
    app.command("render")(render)
    bench.command("render")(bench_render)
