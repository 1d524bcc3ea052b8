"""What the commands share: SCENE and what to render of it (`render`, `run`, `submit`),
the error exit, and the progress bar."""
from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator, Optional

import typer
from pydantic import ValidationError
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from services.pipeline.spec import DEFAULT_SPP, JobSpec, loads_user_json
from services.scene.animation import AnimationSpec
from services.scene.bundle import BUILTIN_PREFIX

SceneArgument = typer.Argument(..., help="a Mitsuba 3 .xml (its folder is the bundle), a .zip bundle, or builtin:NAME")
AnimationOption = typer.Option(None, "--animation", help="animation spec (JSON, DESIGN.md); default: the builtin's own")
FramesOption = typer.Option(None, "--frames", help="start:stop, stop exclusive; default: the whole animation")
SppOption = typer.Option(DEFAULT_SPP, "--spp", min=1, help="samples per pixel")
WidthOption = typer.Option(None, "--width", min=1, help="film width in pixels (with --height)")
HeightOption = typer.Option(None, "--height", min=1, help="film height in pixels (with --width)")
OutOption = typer.Option(..., "--out", help="the job folder (created if missing)")
FilterOption = typer.Option("nlmeans", "--filter", help="nlmeans | none")


def progress_bar() -> Progress:
    """The commands' one progress bar: what is running, done of total, the last step's
    note (each task's `last` field), time taken and left. On stderr: stdout is the
    command's result, which scripts read (not a terminal, rich prints the bar's last
    state there when it stops)."""
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TextColumn("{task.fields[last]}"), TimeElapsedColumn(), TimeRemainingColumn(),
                    console=Console(stderr=True))


@contextmanager
def progress_steps(description: str, total: int | None = None) -> Iterator[Callable[[str], None]]:
    """A progress bar for work that reports each step done: yields the callback it
    calls with the step's note (`total` None where the count is not known ahead)."""
    with progress_bar() as bar:
        task = bar.add_task(description, total=total, last="")
        yield lambda note: bar.update(task, advance=1, last=note)


def fail(message: str) -> "typer.Exit":
    """Print a one-line error (no traceback) and leave with status 2."""
    typer.secho(f"error: {message}", err=True, fg=typer.colors.RED)
    return typer.Exit(2)


def output_folder(path: Path, option: str = "--out") -> Path:
    """`path` made a folder (with its parents), or a clean exit saying why it cannot be."""
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise fail(f"{option} {path} cannot be a folder: {error.strerror}"
                   + (" (it is a file)" if path.is_file() else "")) from None
    return path


def validation_message(error: ValidationError) -> str:
    parts = []
    for item in error.errors():
        where = ".".join(str(p) for p in item["loc"]) or "spec"
        parts.append(f"{where}: {item['msg']}")
    return "; ".join(parts)


def load_animation(path: Optional[Path]) -> Optional[AnimationSpec]:
    if path is None:
        return None
    try:
        return AnimationSpec.model_validate(loads_user_json(Path(path).read_text()))
    except FileNotFoundError:
        raise fail(f"animation file {path} does not exist") from None
    except ValidationError as e:  # a ValueError too, so before the next
        raise fail(f"animation file {path}: {validation_message(e)}") from None
    except ValueError as e:
        raise fail(f"animation file {path} is not JSON: {e}") from None


def job_spec_from_options(scene: str, animation: Optional[Path], frames: Optional[str], spp: int,
                          width: Optional[int], height: Optional[int], filter_method: Optional[str] = None) -> JobSpec:
    """A validated JobSpec, or a clean exit naming the bad option."""
    if (width is None) != (height is None):
        raise fail("give --width and --height together")
    animation_spec = load_animation(animation)
    if animation_spec is None and scene.startswith(BUILTIN_PREFIX):
        from services.scene.builtin import builtin_names, builtin_scene

        name = scene[len(BUILTIN_PREFIX):]
        if name not in builtin_names():
            raise fail(f"unknown built-in scene {scene!r}; built-ins: {', '.join(BUILTIN_PREFIX + n for n in builtin_names())}")
        animation_spec = builtin_scene(name)[1]
    fields = {
        "scene": scene if scene.startswith(BUILTIN_PREFIX) else None,
        "animation": animation_spec,
        "frames": frames,
        "spp": spp,
        "resolution": (width, height) if width else None,
    }
    if filter_method is not None:
        fields["filter"] = {"method": filter_method}
    try:
        return JobSpec.model_validate(fields)
    except ValidationError as e:
        raise fail(validation_message(e)) from None
