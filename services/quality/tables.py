"""Benchmark output: every `pathfarm bench ...` writes `bench-NAME.json` and
`bench-NAME.md` (a markdown table) into its --out folder through this one helper."""
from __future__ import annotations

import json
import math
import platform
from dataclasses import dataclass
from pathlib import Path

from services.store.atomic import write_bytes_atomic


@dataclass(frozen=True)
class BenchmarkOutput:
    json_path: Path
    markdown_path: Path
    markdown: str


def machine_description() -> dict:
    import os

    return {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(), "python": platform.python_version()}


def markdown_table(rows: list[dict], columns: list[str] | None = None) -> str:
    """A GitHub markdown table; floats get 4 significant digits."""
    if not rows:
        return "(no rows)\n"
    columns = columns or list(rows[0])

    def cell(value) -> str:
        if isinstance(value, float):
            return f"{value:.4g}"
        return "—" if value is None else str(value)

    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(cell(row.get(c, "")) for c in columns) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def _json_safe(value):
    """NaN and ±inf (an equal-error spp out of reach, an error of nothing) as null:
    JSON has no such numbers, and other readers refuse Python's NaN token."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {key: _json_safe(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(item) for item in value]
    return value


def write_benchmark(out: Path, name: str, result: dict, rows: list[dict], title: str,
                    columns: list[str] | None = None, notes: str = "") -> BenchmarkOutput:
    """Write `bench-NAME.json` (result + machine) and `bench-NAME.md` (title, table, notes)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    payload = {**result, "machine": machine_description()}
    json_path, md_path = out / f"bench-{name}.json", out / f"bench-{name}.md"
    write_bytes_atomic(json_path, json.dumps(_json_safe(payload), indent=2, allow_nan=False).encode())
    markdown = f"# {title}\n\n{markdown_table(rows, columns)}" + (f"\n{notes}\n" if notes else "")
    write_bytes_atomic(md_path, markdown.encode())
    return BenchmarkOutput(json_path, md_path, markdown)
