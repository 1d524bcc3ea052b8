"""`pathfarm bench flow`, `bench filter` and `bench tradeoff`: the flow and filter
stages measured, and the speed/accuracy trade (DESIGN.md, "The speed/accuracy
harness")."""
from __future__ import annotations

from pathlib import Path

import typer


def bench_flow(
    # no min here: run_flow_benchmark names the least size, set by the endpoint error's border
    size: int = typer.Option(512, "--size", help="width and height of the synthetic pair"),
    repeats: int = typer.Option(15, "--repeats", min=1, help="warm repeats; the best is reported"),
    scene: str = typer.Option(None, "--scene",
                              help="also the flow stage on frames 0-1 of this SCENE (builtin:NAME, .xml or .zip)"),
    width: int = typer.Option(640, "--width", min=1, help="the --scene's render size"),
    height: int = typer.Option(360, "--height", min=1),
    spp: int = typer.Option(16, "--spp", min=1, help="the --scene's samples per pixel"),
    out: Path = typer.Option(Path("out/bench"), "--out"),
) -> None:
    """Time per pair and endpoint error on synthetic pairs with known motion (and a scene's pair)."""
    from pathfarm.commands.options import fail, output_folder, progress_steps
    from services.quality.bench import run_flow_benchmark

    try:
        with progress_steps("bench flow") as step_done:
            result = run_flow_benchmark(output_folder(out), size=size, repeats=repeats, scene=scene,
                                        scene_size=(width, height), scene_spp=spp, progress=step_done)
    except ValueError as error:
        raise fail(str(error)) from None
    typer.echo(result.markdown)
    typer.echo(f"wrote {result.json_path} and {result.markdown_path}")


def bench_filter(
    # 2: the synthetic frames' features have gradients, of two pixels at least
    width: int = typer.Option(1280, "--width", min=2),
    height: int = typer.Option(720, "--height", min=2),
    spp: int = typer.Option(16, "--spp", min=1),
    repeats: int = typer.Option(2, "--repeats", min=1, help="warm repeats; the best is reported"),
    scene: str = typer.Option(None, "--scene",
                              help="also filter frame 1 of this SCENE (builtin:NAME, .xml or .zip) rendered at the same size"),
    out: Path = typer.Option(Path("out/bench"), "--out"),
) -> None:
    """Seconds per frame (all default components, 3 frames) against OIDN, with relMSE."""
    from pathfarm.commands.options import fail, output_folder, progress_steps
    from services.quality.bench import run_filter_benchmark

    try:
        with progress_steps("bench filter") as step_done:
            result = run_filter_benchmark(output_folder(out), width=width, height=height, spp=spp, repeats=repeats,
                                          rendered_scene=scene, progress=step_done)
    except ValueError as error:
        raise fail(str(error)) from None
    typer.echo(result.markdown)
    typer.echo(f"wrote {result.json_path} and {result.markdown_path}")


def bench_tradeoff(
    scene: str = typer.Option("builtin:cornell-glass", "--scene",
                              help="SCENE: builtin:NAME (default: moving glass and metal), an .xml or a .zip"),
    max_spp: int = typer.Option(256, "--max-spp", min=2, help="spp 1, 2, 4, ... up to this"),
    reference_factor: int = typer.Option(16, "--reference-factor", min=16, help="reference spp = this x max spp"),
    frames: int = typer.Option(3, "--frames", min=2, help="how many frames, from frame 0 (a count, not start:stop)"),
    width: int = typer.Option(320, "--width", min=1),
    height: int = typer.Option(240, "--height", min=1),
    out: Path = typer.Option(Path("out/bench"), "--out"),
) -> None:
    """relMSE, temporal error and equal-error spp of the filter, spatial NL-means and OIDN, against time."""
    from pathfarm.commands.options import fail, output_folder, progress_steps
    from services.quality.tradeoff import TradeoffConfig, run_tradeoff, spps_up_to

    try:
        config = TradeoffConfig(scene=scene, spps=spps_up_to(max_spp), reference_factor=reference_factor,
                                frames=frames, width=width, height=height)
    except ValueError as error:
        raise fail(str(error)) from None
    output_folder(out)
    steps = config.reference_passes + len(config.spps) * 2 * frames
    with progress_steps("tradeoff", steps) as step_done:
        try:
            result = run_tradeoff(out, config, step_done)
        except ValueError as error:
            raise fail(str(error)) from None
    typer.echo(result.markdown)
    typer.echo(f"wrote {result.json_path} and {result.markdown_path}")


def register(app: typer.Typer, bench: typer.Typer) -> None:
    bench.command("flow")(bench_flow)
    bench.command("filter")(bench_filter)
    bench.command("tradeoff")(bench_tradeoff)
