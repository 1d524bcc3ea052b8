#!/usr/bin/env bash
# docker compose for pathfarm on any Docker host, with or without a registry:
#
#   deploy/compose.sh up --build -d --wait --scale worker=2
#
# 1. BASE_IMAGE (environment, else .env, else python:3.11-slim-bookworm) is used when it
#    is present or can be pulled; otherwise deploy/build-base-image.sh builds a local one
#    (debootstrap, no registry) and BASE_IMAGE names that.
# 2. Runs `docker compose` where the plugin exists, else Debian's `docker-compose` (v1),
#    for which `up --wait` is done here: v1 has no such flag, so this waits until every
#    container of the project is healthy (or running, where it has no health check).
set -euo pipefail
cd "$(dirname "$0")/.."

# Without .env this is empty, not a failure (which `set -e` would end the script on, silently).
env_value() { if [ -f .env ]; then sed -n "s/^$1=//p" .env | tail -n 1; fi; }

# Only what may build the image needs its base: `down -v` or `ps` must not pull or
# debootstrap one first.
# The subcommand is the first word that is neither an option nor an option's value, so
# that a project or file named "up" or "build" (-p up down) decides nothing.
args_in=("$@")
subcommand="" at=0
while [ $at -lt ${#args_in[@]} ]; do
  case "${args_in[$at]}" in
    -f|--file|-p|--project-name|--profile|--env-file|--project-directory|--ansi|--progress|--parallel|-H|--host|--context)
      at=$((at + 2)) ;;
    -*) at=$((at + 1)) ;;
    *) subcommand=${args_in[$at]}; break ;;
  esac
done
builds=false
may_build=false
case "$subcommand" in
  build) builds=true; may_build=true ;;
  up|run|create) may_build=true
    for arg in "${args_in[@]:$at}"; do [ "$arg" = --build ] && builds=true; done ;;
esac

BASE_IMAGE=${BASE_IMAGE:-$(env_value BASE_IMAGE)}
BASE_IMAGE=${BASE_IMAGE:-python:3.11-slim-bookworm}
if $may_build && ! docker image inspect "$BASE_IMAGE" >/dev/null 2>&1 && ! docker pull -q "$BASE_IMAGE" >/dev/null 2>&1; then
  echo "compose.sh: $BASE_IMAGE is not here and cannot be pulled; using a local base image" >&2
  BASE_IMAGE=$(deploy/build-base-image.sh | tail -n 1)
fi
export BASE_IMAGE

# A build leaves the image it replaced dangling: remove those, of pathfarm's image only.
prune_superseded() {
  if $builds; then docker image prune -f --filter label=pathfarm.image=app >/dev/null 2>&1 || true; fi
}

if docker compose version >/dev/null 2>&1; then compose=(docker compose); else compose=(docker-compose); fi

# `down` takes the profiles' services (flower) with the rest: without their profile
# compose leaves them running, and with them the network and the store volume, so
# `down -v` failed. Not where the user chose profiles (--profile, COMPOSE_PROFILES).
if [ "$subcommand" = down ] && [ -z "${COMPOSE_PROFILES:-}" ]; then
  chosen=false
  for arg in "${args_in[@]:0:$at}"; do [ "$arg" = --profile ] && chosen=true; done
  if ! $chosen; then
    every_profile=()
    for profile in $("${compose[@]}" "${args_in[@]:0:$at}" config --profiles 2>/dev/null); do
      every_profile+=(--profile "$profile")
    done
    args_in=("${args_in[@]:0:$at}" "${every_profile[@]}" "${args_in[@]:$at}")
    at=$((at + ${#every_profile[@]}))
  fi
fi

if [ "${compose[0]}" = docker ]; then
  status=0
  docker compose "${args_in[@]}" || status=$?
  prune_superseded
  exit $status
fi

args=()
wait_healthy=false
for ((i = 0; i < ${#args_in[@]}; i++)); do
  if [ "$subcommand" = up ] && [ $i -gt $at ] && [ "${args_in[$i]}" = "--wait" ]; then
    wait_healthy=true
    continue
  fi
  args+=("${args_in[$i]}")
done
status=0
"${compose[@]}" "${args[@]}" || status=$?
prune_superseded
if ! $wait_healthy || [ $status -ne 0 ]; then
  exit $status
fi

# The options before `up` (-p NAME, -f FILE, ...) select the project whose containers
# are waited for.
project_options=("${args_in[@]:0:$at}")
deadline=$(( $(date +%s) + ${COMPOSE_WAIT_TIMEOUT:-300} ))
while :; do
  pending=""
  for id in $("${compose[@]}" "${project_options[@]}" ps -q); do
    state=$(docker inspect -f '{{.Name}} {{.State.Status}} {{if .State.Health}}{{.State.Health.Status}}{{else}}none{{end}}' "$id")
    read -r name running health <<<"$state"
    if [ "$running" != running ]; then
      echo "compose.sh: container ${name#/} is $running" >&2
      exit 1
    fi
    [ "$health" = healthy ] || [ "$health" = none ] || pending="$pending ${name#/}"
  done
  [ -z "$pending" ] && exit 0
  if [ "$(date +%s)" -ge "$deadline" ]; then
    echo "compose.sh: not healthy in time:$pending" >&2
    exit 1
  fi
  sleep 1
done
