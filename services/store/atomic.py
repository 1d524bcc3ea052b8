"""Write-then-rename, so a reader (or a redelivered task) never sees half a file."""
from __future__ import annotations

import os
import re
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterable, Iterator


# What atomic_path names its temporaries: "." + the final name + ".pathfarm-" +
# mkstemp's eight random characters + the final suffix
# (".0003.exr.pathfarm-k2v9_x1a.exr"). The tag keeps a user's own dotfiles in a job
# folder (".env.defaults" has the shape of the rest) from being taken for one.
_TEMPORARY_TAG = ".pathfarm-"
_TEMPORARY = re.compile(r"^\..+" + re.escape(_TEMPORARY_TAG) + r"[a-z0-9_]{8}(\.[^.]+)?$")


@contextmanager
def atomic_path(final: Path) -> Iterator[Path]:
    """Yield a temporary path beside `final`; rename it over `final` on success.

    The folder `final` goes in is made if missing, but not the folders above it: a
    stage still writing into a job that was deleted meanwhile (its SIGKILL not yet
    arrived) must fail with FileNotFoundError, not bring the job's folder back."""
    final = Path(final)
    final.parent.mkdir(exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{final.name}{_TEMPORARY_TAG}", suffix=final.suffix, dir=final.parent)
    os.close(fd)
    os.chmod(tmp, 0o644)  # mkstemp's 0600 would hide outputs from other users of the store
    try:
        yield Path(tmp)
        os.replace(tmp, final)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_bytes_atomic(final: Path, data: bytes) -> None:
    with atomic_path(final) as tmp:
        tmp.write_bytes(data)


def remove_leftover_temporaries(folders: Iterable[Path]) -> int:
    """Remove the temporaries that writers killed mid-write left in `folders` (a
    SIGKILL, which is how a stage is cancelled, runs no cleanup: a 720p render's is
    143 MB); returns how many. Only where no writer of theirs can still be running:
    before a job is retried or finalized."""
    removed = 0
    for folder in folders:
        for path in Path(folder).glob(".*"):
            if _TEMPORARY.match(path.name) and path.is_file():
                path.unlink(missing_ok=True)
                removed += 1
    return removed
