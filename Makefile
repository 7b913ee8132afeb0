# `make run` and `make test` set everything up themselves on a fresh machine:
# the virtual environment at .venv, the package with its dependencies, and the Debian packages
# MuJoCo's offscreen renderer (Mesa EGL) and the viz test (Chromium) need.
# constraints.txt pins the exact versions the tests and the committed recordings were made with
# (a replay is bit-exact only with the same numerics); regenerate it with `pip freeze`.
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: run test lint bench sysdeps setup clean

$(PY):
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip

$(STAMP): pyproject.toml constraints.txt | $(PY)
	$(PY) -m pip install -q -c constraints.txt -e '.[dev,panda,ray]'
	touch $(STAMP)

# Mesa EGL for MuJoCo's offscreen renderer; Chromium renders the viz page in its test.
SYSPKGS := libegl1 libegl-mesa0 libopengl0 libgl1-mesa-dri libgbm1 chromium

sysdeps:
	@missing=$$(for p in $(SYSPKGS); do dpkg -s $$p >/dev/null 2>&1 || echo $$p; done); \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:" $$missing; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing >/dev/null; \
	fi

setup: sysdeps $(STAMP)

run: setup
	$(VENV)/bin/peghole run -c configs/default.yaml

test: setup
	@$(PY) -m pytest -q; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no tests: that is a failure"; exit 1; fi; \
	exit $$rc

# ruff (line length 100 enforced) and mypy with pydantic's plugin over peghole_cli, backends,
# tests and tools (the file list is [tool.mypy] files in pyproject.toml).
lint: setup
	$(VENV)/bin/ruff check peghole_cli backends tests tools
	$(VENV)/bin/mypy

bench: setup
	@for b in tools/bench_*.py; do echo "== $$b"; $(PY) $$b || exit $$?; done

clean:
	rm -rf runs .pytest_cache
