# `make demo` and `make test` each run the idempotent `make setup` first, so a clean
# clone on a fresh machine needs nothing else.
SHELL := /bin/bash
VENV  ?= .venv
PY    := $(VENV)/bin/python
# libtbb12: numba's TBB threading layer, which lets the filter run two components'
# kernels at once (its own workqueue layer aborts on that). python3-venv: Debian's
# python3 makes no venv without it.
APT_PACKAGES := libllvm19 libatomic1 libtbb12 redis-server openimageio-tools ffmpeg chromium debootstrap ca-certificates \
                docker-compose python3-venv
STAMP := $(VENV)/.installed-$(shell cat pyproject.toml constraints.txt | sha1sum | cut -c1-12)

.PHONY: setup system-packages demo test bench clean lock

# warm-up compiles the flow and filter kernels into numba's cache (a minute the first
# time, seconds once cached), so that the first job, test or demo does not.
setup: system-packages $(STAMP)
	$(VENV)/bin/pathfarm warm-up

# Dr.Jit 1.5 aborts inside Debian's LLVM 14/15, so libllvm19 is required.
system-packages:
	@missing=""; for p in $(APT_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing system packages:$$missing"; \
	  export DEBIAN_FRONTEND=noninteractive; \
	  apt-get update -qq && apt-get install -y -qq --no-install-recommends $$missing; \
	fi

$(STAMP): pyproject.toml constraints.txt | system-packages  # python3-venv first, under make -j too
	$(PY) -m pip --version >/dev/null 2>&1 || python3 -m venv --clear $(VENV)  # a venv made without ensurepip has no pip
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints.txt -e '.[test]'
	rm -f $(VENV)/.installed-*
	touch $@

demo: setup
	$(VENV)/bin/pathfarm demo --out out/demo

test: setup
	$(PY) -m pytest -q

bench: setup
	$(VENV)/bin/pathfarm bench render --out out/bench

# A fresh resolve of pyproject.toml's ranges, in a throwaway venv, becomes the new pins.
# async-timeout too, which redis pulls in only on Python < 3.11.3: the image's
# (bookworm's 3.11.2) and not this host's, so the image would get whatever is newest.
lock:
	rm -rf .venv-lock && python3 -m venv .venv-lock
	.venv-lock/bin/pip install -q --upgrade pip && .venv-lock/bin/pip install -q -e '.[test]'
	.venv-lock/bin/pip install -q async-timeout
	{ sed -n '/^#/p' constraints.txt; .venv-lock/bin/pip list --format=freeze --exclude-editable \
	  | grep -v -i -E '^(pip|setuptools|wheel)=='; } > constraints.txt.new
	mv constraints.txt.new constraints.txt && rm -rf .venv-lock

clean:
	rm -rf out .pytest_cache
