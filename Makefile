# Fresh-machine entry points. Each target installs what it needs into .venv first.
# torch is installed explicitly (CPU build) before the package, so that the package's plain
# `torch` requirement does not pull a multi-GB CUDA build.
VENV ?= .venv
PY := $(VENV)/bin/python

.PHONY: demo test test-px4

$(VENV)/.installed: pyproject.toml setup.py $(wildcard filter/*.c)
	python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[test]'
	# MAVProxy, a ground station of the PX4 SITL suite, without its GUI dependencies (opencv-python would
	# replace the headless OpenCV; vtk is 100+ MB): its console needs only these.
	$(PY) -m pip install --quiet --no-deps MAVProxy==1.8.75 pyserial pynmeagps defusedxml
	touch $@

demo: $(VENV)/.installed
	$(VENV)/bin/safer-splat demo

test: $(VENV)/.installed
	$(PY) -m pytest

# The real PX4 SITL suite only (README 'Real PX4 SITL'); needs PX4_SITL_BUILD.
test-px4: $(VENV)/.installed
	$(PY) -m pytest -m px4 sitl_tests
