"""Benchmark output: every `pathfarm bench ...` writes `bench-NAME.json` and
`bench-NAME.md` (a markdown table) into its --out folder through this one helper,
and names the job folders it renders into there (`scene_folder`)."""
from __future__ import annotations

import json
import math
import os
import platform
import re
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

from services.store.atomic import write_bytes_atomic


@dataclass(frozen=True)
class BenchmarkOutput:
    json_path: Path
    markdown_path: Path
    markdown: str


# What a benchmark's figures depend on besides the code: the libraries that run its
# kernels (DIS and the refinement change between OpenCV releases, numba's LLVM between
# numba's) and the renderer's.
BENCHMARKED_LIBRARIES = ("numpy", "numba", "llvmlite", "opencv-contrib-python-headless", "mitsuba", "drjit",
                         "pyoidn", "OpenEXR")


def scene_folder(scene: str, *details: str) -> str:
    """A folder's name for the renders of `scene` with these details (size, spp,
    frames): a run of another scene or spec into the same --out then renders into a
    folder of its own, instead of stopping at a job of another spec."""
    return "-".join([re.sub(r"[^A-Za-z0-9.]+", "-", scene).strip("-"), *details])


def cpu_description(cpuinfo: str, llvm_cpu: str) -> dict:
    """The CPU as /proc/cpuinfo and LLVM name it. A virtual machine's model name is
    often the vendor's family alone ("AMD EPYC"); family and model numbers and LLVM's
    name for the core (`znver1`, `znver5`, `skylake-avx512`) tell the generation: two
    machines that both called themselves "AMD EPYC", a Zen 1 and a Zen 5, filtered the
    1280x720 cornell-glass frame in 9.5 s and 2.1 s (docs/MEASUREMENTS.md)."""
    fields: dict[str, str] = {}
    for line in cpuinfo.splitlines():
        key, _, value = line.partition(":")
        if not line.strip():
            break  # the first processor's block is enough: they are alike
        fields.setdefault(key.strip(), value.strip())
    flags = set(fields.get("flags", "").split())
    vector = "AVX-512" if "avx512f" in flags else "AVX2" if "avx2" in flags else "AVX" if "avx" in flags else "SSE"
    return {"model_name": fields.get("model name", platform.processor() or platform.machine()),
            "family": fields.get("cpu family"), "model": fields.get("model"), "llvm_cpu": llvm_cpu,
            "vector": vector}


def library_versions() -> dict[str, str | None]:
    versions = {}
    for name in BENCHMARKED_LIBRARIES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def machine_description() -> dict:
    import llvmlite.binding as llvm

    try:
        cpuinfo = Path("/proc/cpuinfo").read_text()
    except OSError:  # not Linux
        cpuinfo = ""
    return {"cpu": cpu_description(cpuinfo, llvm.get_host_cpu_name()), "cores": os.cpu_count(),
            "python": platform.python_version(), "libraries": library_versions()}


def machine_line(machine: dict) -> str:
    """One line for a benchmark's notes: the CPU and the libraries its figures came from."""
    cpu = machine["cpu"]
    numbers = f"family {cpu['family']} model {cpu['model']}, " if cpu["family"] else ""
    libraries = ", ".join(f"{name} {version}" for name, version in machine["libraries"].items() if version)
    return (f"Machine: {cpu['model_name']} ({cpu['llvm_cpu']}, {numbers}{cpu['vector']}), {machine['cores']} cores, "
            f"Python {machine['python']}; {libraries}.")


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
    machine = machine_description()
    payload = {**result, "machine": machine}
    json_path, md_path = out / f"bench-{name}.json", out / f"bench-{name}.md"
    write_bytes_atomic(json_path, json.dumps(_json_safe(payload), indent=2, allow_nan=False).encode())
    markdown = (f"# {title}\n\n{markdown_table(rows, columns)}" + (f"\n{notes}\n" if notes else "")
                + f"\n{machine_line(machine)}\n")
    write_bytes_atomic(md_path, markdown.encode())
    return BenchmarkOutput(json_path, md_path, markdown)
