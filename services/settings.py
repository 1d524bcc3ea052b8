"""The one settings object. Every knob a deployment may turn is read here, from the
environment (prefix PATHFARM_) or a `.env` file; nothing else reads os.environ for
configuration."""
from __future__ import annotations

from functools import cached_property, lru_cache
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


class Limits(BaseSettings):
    """Bounds enforced on every job, with a 4xx (API) or a clear error (CLI)."""

    model_config = SettingsConfigDict(env_prefix="PATHFARM_LIMIT_", env_file=".env", extra="ignore")

    upload_bytes: int = Field(256 * 1024 * 1024, gt=0)
    resolution: int = Field(4096, gt=0, description="largest width or height in pixels")
    spp: int = Field(65536, gt=0)
    frames: int = Field(10000, gt=0)
    max_depth: int = Field(64, gt=0)
    image_pixels: int = Field(
        16384 * 8192, gt=0, description="pixels of all the images a scene references (textures, environment "
        "maps) together: Mitsuba decodes each in full, into floats, in the process that checks the job (the API's)")
    mesh_bytes: int = Field(
        2 * 1024 ** 3, gt=0, description="bytes that the .serialized meshes a scene loads declare they decode to, "
        "all together: their zlib streams let a few-KB file declare gigabytes, which Mitsuba allocates in the process "
        "that checks the job (the API's) and in every worker. 2 GiB is some 75 million triangles with normals and uvs "
        "(28 bytes each in single precision), the order of image_pixels' 1.6 GB of floats; PLY, OBJ and STL are "
        "uncompressed, so upload_bytes bounds them")


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="PATHFARM_", env_file=".env", extra="ignore")

    redis_url: str | None = Field(
        None,
        description="Celery broker and state store. Unset: `run`/`demo` use the in-process executor.",
    )
    store: Path = Field(Path("pathfarm-store"), description="folder holding one folder per job")
    tokens: str = Field("", description="comma-separated token:owner pairs, or @file with one per line")
    variant: str | None = Field(None, description="Mitsuba variant; default cuda_ad_rgb if a GPU answers, else llvm_ad_rgb")
    libllvm_path: Path = Field(Path("/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1"))
    glossy_threshold: float = Field(0.1, gt=0, description="Beckmann roughness below which a glossy lobe is R/T, not D")
    exr_compression: Literal["zip", "zips", "piz", "rle", "none"] = Field(
        "zip", description="lossless compression of every EXR a stage writes: a disk-against-time choice for the "
        "shared store (a 1280x720 render on 2 cores: zip 143 MB, 1.6 s to write; rle 216 MB, 0.8 s; none 402 MB, 0.6 s)")
    exr_threads: int = Field(
        0, ge=0, description="threads OpenEXR compresses and decompresses each file with; 0: one per CPU the "
        "process may use (a 1280x720 zip render on 2 cores: written in 1.6 s and read in 0.65 s, against 2.6 s and "
        "1.0 s on one thread)")
    limits: Limits = Field(default_factory=Limits)
    task_attempts: int = Field(3, ge=1, description="starts of one stage instance (a lost worker counts) before it is marked failed")
    retry_backoff_s: float = Field(2.0, ge=0, description="first retry delay; doubles with each further attempt")
    visibility_timeout_s: int = Field(
        300, gt=0, description="a running stage renews its message's lease with the broker a few times in this "
        "span; once a worker stopped renewing (its machine lost) for this long, its stage goes to another worker. "
        "Any stage length is fine; shorter brings a lost machine's work back sooner")
    worker_stop_wait_s: float = Field(
        10.0, ge=0, description="a worker told to stop now (SIGQUIT, which docker compose sends) lets its running "
        "stage finish for up to this long, then stops it and gives its message back to the queue for another worker")

    @field_validator("tokens")
    @classmethod
    def _tokens_parse(cls, value: str) -> str:
        cls.parse_tokens(value)  # fail at start-up, not at the first request
        return value

    @staticmethod
    def parse_tokens(value: str) -> dict[str, str]:
        """token -> owner. `@path` reads one `token:owner` per line."""
        text = Path(value[1:]).read_text() if value.startswith("@") else value.replace(",", "\n")
        pairs: dict[str, str] = {}
        for line in text.splitlines():
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            token, sep, owner = (part.strip() for part in line.partition(":"))
            if not sep or not token or not owner:
                raise ValueError(f"PATHFARM_TOKENS entry {line!r} is not token:owner")
            pairs[token] = owner
        return pairs

    @cached_property
    def token_owners(self) -> dict[str, str]:
        # once per settings object: an @file is read at the first request, not at each
        return self.parse_tokens(self.tokens)


@lru_cache
def get_settings() -> Settings:
    return Settings()
