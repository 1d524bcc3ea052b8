# pathfarm on docker compose: redis, the api (with the dashboard) and scalable workers.
#
#   deploy/compose.sh up --build -d --wait --scale worker=2
#
# deploy/compose.sh builds a local base image first where no registry answers, then runs
# docker compose (or docker-compose). With a registry, plain `docker compose up --build`
# works too. Configuration: .env (PATHFARM_* settings, API_PORT).

x-image: &image
  image: pathfarm/pathfarm:local
  build:
    context: .
    dockerfile: deploy/Dockerfile
    args:
      BASE_IMAGE: ${BASE_IMAGE:-python:3.11-slim-bookworm}

x-farm: &farm
  env_file: .env
  environment:
    # Addresses inside the compose network, not settings a user picks.
    PATHFARM_REDIS_URL: redis://redis:6379/0
    PATHFARM_STORE: /var/lib/pathfarm/store
    # How long the stage of a worker whose machine vanished waits before another worker
    # gets it (a running stage renews its lease, so any stage length is fine).
    PATHFARM_VISIBILITY_TIMEOUT_S: ${PATHFARM_VISIBILITY_TIMEOUT_S:-300}
    # How long a stopping worker lets its running stage finish (stop_grace_period is longer).
    PATHFARM_WORKER_STOP_WAIT_S: ${PATHFARM_WORKER_STOP_WAIT_S:-10}
  volumes:
    - store:/var/lib/pathfarm/store
  depends_on:
    redis:
      condition: service_healthy
  restart: unless-stopped

services:
  redis:
    <<: *image
    command: ["redis-server", "/etc/pathfarm/redis.conf"]
    volumes:
      - redis-data:/var/lib/pathfarm/redis
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 2s
      timeout: 3s
      retries: 30
    restart: unless-stopped

  api:
    <<: [*image, *farm]
    command: ["pathfarm", "serve", "--host", "0.0.0.0", "--port", "8000"]
    ports:
      - "${API_HOST:-127.0.0.1}:${API_PORT:-8000}:8000"
    healthcheck:
      test: ["CMD", "python", "-c",
             "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=3).status != 200)"]
      interval: 3s
      timeout: 5s
      retries: 40

  worker:
    <<: [*image, *farm]
    command: ["pathfarm", "worker"]
    # SIGQUIT is Celery's cold shutdown: the running stage may finish within
    # PATHFARM_WORKER_STOP_WAIT_S (10 s), else it is stopped and its message goes back
    # to the queue for another worker at once. SIGTERM's warm shutdown would wait for
    # the stage, and the SIGKILL at the end of the grace period would leave its message
    # unacknowledged for the whole visibility timeout (5 minutes).
    stop_signal: SIGQUIT
    stop_grace_period: 30s

  flower:
    <<: [*image, *farm]
    profiles: ["flower"]
    command: ["celery", "--broker=redis://redis:6379/0", "flower", "--port=5555"]
    ports:
      - "${FLOWER_HOST:-127.0.0.1}:${FLOWER_PORT:-5555}:5555"

volumes:
  store:
  redis-data:
