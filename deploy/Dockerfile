# One image for pathfarm's api, workers and redis; docker-compose.yml picks the command.
#
# BASE_IMAGE is any Debian bookworm with Python 3.11: the official python image where a
# registry answers, or the image deploy/build-base-image.sh makes where none does
# (it already holds the system libraries and the dependencies below, so every step
# here then finds its work done and reaches no network).
ARG BASE_IMAGE=python:3.11-slim-bookworm
FROM ${BASE_IMAGE}
# deploy/compose.sh removes superseded builds (dangling images) by this label only.
LABEL pathfarm.image=app

# Dr.Jit aborts inside Debian's LLVM 14/15, so libLLVM 19 (and libatomic) it is;
# services/mitsuba_env.py points DRJIT_LIBLLVM_PATH at it. libtbb12 is numba's TBB
# threading layer (the filter runs two components at once). redis-server serves the
# compose file's redis from this same image, as no other image can be pulled here.
# Not root: the store and redis' AOF are the only places written; named volumes take
# their owner from these folders the first time they are mounted.
RUN missing=""; \
    for p in libllvm19 libatomic1 libtbb12 redis-server; do dpkg -s "$p" >/dev/null 2>&1 || missing="$missing $p"; done; \
    if [ -n "$missing" ]; then \
      apt-get update \
      && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends $missing \
      && rm -rf /var/lib/apt/lists/*; \
    fi \
 && useradd --system --user-group --home-dir /var/lib/pathfarm pathfarm \
 && mkdir -p /var/lib/pathfarm/store /var/lib/pathfarm/redis /var/lib/pathfarm/numba-cache \
 && chown -R pathfarm:pathfarm /var/lib/pathfarm

ENV VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
    PYTHONUNBUFFERED=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    HOME=/var/lib/pathfarm \
    PATHFARM_STORE=/var/lib/pathfarm/store \
    NUMBA_CACHE_DIR=/var/lib/pathfarm/numba-cache
RUN [ -x /opt/venv/bin/python ] || python3 -m venv /opt/venv

# Dependencies from pyproject.toml alone, at constraints.txt's versions, before any
# source is copied, so that editing the code reuses this (slow) layer. The finalize
# stage's ffmpeg is imageio-ffmpeg's static build (libx264 inside, only libc needed),
# put on PATH: one wheel, where Debian's ffmpeg is a hundred library packages and
# debootstrap would have to fetch them.
COPY pyproject.toml constraints.txt deploy/image-requirements.txt /src/
RUN python -c "import tomllib; p = tomllib.load(open('/src/pyproject.toml', 'rb')); \
print('\n'.join(p['project']['dependencies'] + p['build-system']['requires'] + ['wheel']))" \
      > /tmp/requirements.txt \
 && cat /src/image-requirements.txt >> /tmp/requirements.txt \
 && pip install --no-cache-dir -r /tmp/requirements.txt -c /src/constraints.txt \
 && ln -sf "$(python -c 'import imageio_ffmpeg; print(imageio_ffmpeg.get_ffmpeg_exe())')" /opt/venv/bin/ffmpeg \
 && ffmpeg -hide_banner -encoders | grep -q libx264
COPY deploy/redis.conf /etc/pathfarm/redis.conf

# The sources (.dockerignore lets only the packages through).
COPY . /src
RUN pip install --no-cache-dir --no-deps --no-build-isolation /src && rm -rf /src/build /src/*.egg-info
USER pathfarm
WORKDIR /var/lib/pathfarm
# The flow and filter kernels compiled into numba's cache now, so that no worker's first
# job spends a minute compiling them. numba keys its cache by the CPU: on a host of
# another CPU the first job compiles them into the same (writable) folder instead.
RUN pathfarm warm-up
EXPOSE 8000
CMD ["pathfarm", "serve", "--host", "0.0.0.0", "--port", "8000"]
