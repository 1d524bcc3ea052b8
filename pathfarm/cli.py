"""`pathfarm` CLI (DESIGN.md, "CLI"). Each area registers its own commands, so the
render, farm and quality commands stay beside nothing but their own imports."""
from __future__ import annotations

import typer

from pathfarm.commands import farm, quality, render

app = typer.Typer(no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False,
                  help="pathfarm: a render farm for animations with light-path decomposition and spatio-temporal denoising.")
bench = typer.Typer(no_args_is_help=True, help="Benchmarks: write JSON + a markdown table (and plots) to --out.")
app.add_typer(bench, name="bench")

for module in (render, quality, farm):
    module.register(app, bench)


def main() -> None:
    app()
