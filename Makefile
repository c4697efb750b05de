# make demo: the main job on the embedded default.  make test: the test suite.
# Both create .venv when it is missing and install the project into it.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip --disable-pip-version-check -q
export DEPTHAI_TELEMETRY := 0

.PHONY: demo test install install-test bench clean

$(VENV)/.runtime: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install -e .
	touch $@

# torch 2.13.0 is the CPU build; a bare "torch" would pull a multi-GB CUDA build.
$(VENV)/.testdeps: $(VENV)/.runtime
	$(PIP) install "torch==2.13.0"
	$(PIP) install -e ".[test,train]"
	touch $@

install: $(VENV)/.runtime
install-test: $(VENV)/.testdeps

demo: $(VENV)/.runtime
	$(VENV)/bin/any6d demo --config config/default.yaml --out out

test: $(VENV)/.testdeps
	$(PY) -m pytest tests

bench: $(VENV)/.testdeps
	mkdir -p out/bench
	for w in render refiner register track zenoh replay; do $(VENV)/bin/any6d bench $$w --json out/bench/$$w.json || exit 1; done

clean:
	rm -rf out .cache
