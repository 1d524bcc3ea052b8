"""Run one stage instance with its log captured: the one place where a stage is
called, shared by the in-process executor and the Celery tasks.

Every attempt appends to `logs/<stage>-TTTT.log`: a header, whatever the stage logs
(from this thread only, so two stages running side by side do not mix their logs),
and the traceback when it fails.
"""
from __future__ import annotations

import logging
import os
import socket
import threading
import time
import traceback
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from services.pipeline.graph import TaskKey
from services.pipeline.spec import JobSpec
from services.store.layout import JobLayout


def run_stage(layout: JobLayout, spec: JobSpec, key: TaskKey) -> None:
    """Call the stage function. Imported here, not at the top: the graph, the API and
    the Celery main process must not load Mitsuba."""
    if key.stage == "render":
        from services.render.stage import render_frame

        render_frame(layout, spec, key.t)
    elif key.stage == "flow":
        from services.flow.stage import flow_pair

        flow_pair(layout, key.t)
    elif key.stage == "filter":
        from services.filter.stage import filter_frame

        filter_frame(layout, spec, key.t)
    else:
        from services.pipeline.finalize import finalize

        finalize(layout, spec)


class _ThisThread(logging.Filter):
    def __init__(self):
        super().__init__()
        self.ident = threading.get_ident()

    def filter(self, record: logging.LogRecord) -> bool:
        return record.thread == self.ident


@contextmanager
def captured_log(path: Path, header: str) -> Iterator[None]:
    path.parent.mkdir(exist_ok=True)  # not its parents, as atomic_path, for a deleted job
    handler = logging.FileHandler(path, mode="a", encoding="utf-8")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    handler.addFilter(_ThisThread())
    handler.setLevel(logging.INFO)
    root = logging.getLogger()
    if root.level > logging.INFO:
        # Stages log progress at INFO; without this the default WARNING drops it
        # before any handler (the console's last-resort handler still shows WARNING+).
        root.setLevel(logging.INFO)
    root.addHandler(handler)
    try:
        with path.open("a", encoding="utf-8") as log:
            log.write(header + "\n")
        yield
    except BaseException:
        with path.open("a", encoding="utf-8") as log:
            log.write(traceback.format_exc())
        raise
    finally:
        root.removeHandler(handler)
        handler.close()


def worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def execute(layout: JobLayout, spec: JobSpec, key: TaskKey, attempt: int) -> float:
    """Run the stage, log it, and return its wall seconds; the stage's exception
    propagates after its traceback is in the log."""
    started = time.perf_counter()
    header = f"=== {key} attempt {attempt} on {worker_name()} at {time.strftime('%Y-%m-%d %H:%M:%S')}"
    with captured_log(layout.log(key.filename), header):
        run_stage(layout, spec, key)
        seconds = round(time.perf_counter() - started, 6)
        logging.getLogger("pathfarm.pipeline").info("%s done in %.3f s", key, seconds)
    return seconds


def describe(exc: BaseException) -> str:
    """One line for the API: the exception's type and message."""
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__
