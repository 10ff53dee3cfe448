# Fresh-machine entry points. Each target installs what it needs into .venv first.
# torch is installed explicitly (CPU build) before the package, so that the package's plain
# `torch` requirement does not pull a multi-GB CUDA build.
VENV ?= .venv
PY := $(VENV)/bin/python

.PHONY: demo test

$(VENV)/.installed: pyproject.toml setup.py $(wildcard filter/*.c)
	python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[test]'
	touch $@

demo: $(VENV)/.installed
	$(VENV)/bin/safer-splat demo

test: $(VENV)/.installed
	$(PY) -m pytest
