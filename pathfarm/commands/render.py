"""Commands registered on the pathfarm CLI."""
from __future__ import annotations

import typer


def register(app: typer.Typer, bench: typer.Typer) -> None:
    pass
