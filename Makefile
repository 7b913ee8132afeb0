# `make run` and `make test` set everything up themselves on a fresh machine:
# the virtual environment at .venv, the package with its dependencies, and the Debian packages
# MuJoCo's offscreen renderer needs (Mesa EGL).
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

$(STAMP): pyproject.toml | $(PY)
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

sysdeps:
	@if ! ldconfig -p | grep -q 'libEGL_mesa.so.0' || ! ls /usr/lib/*/dri/swrast_dri.so >/dev/null 2>&1; then \
	  echo "installing Mesa EGL for offscreen rendering (libegl1 libegl-mesa0 libgl1-mesa-dri)"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq \
	    libegl1 libegl-mesa0 libgl1-mesa-dri libgl1 >/dev/null; \
	fi

setup: sysdeps $(STAMP)

run: setup
	$(VENV)/bin/peghole run -c configs/default.yaml

test: setup
	@$(PY) -m pytest -q; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no tests: that is a failure"; exit 1; fi; \
	exit $$rc

lint: setup
	$(VENV)/bin/ruff check peghole_cli backends tests tools
	$(VENV)/bin/mypy

bench: setup
	@for b in tools/bench_*.py; do echo "== $$b"; $(PY) $$b || exit $$?; done

clean:
	rm -rf runs .pytest_cache
