# Every user-facing target does its own set-up on a fresh Debian machine (Python 3.11).
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
PIP    := $(VENV)/bin/pip
DATA   ?= ../shared/data
STORE  ?= model_store
HOST   ?= 127.0.0.1
PORT   ?= 8000
# System libraries open3d needs at import time (Debian package names).
SYSTEM_LIBS := libusb-1.0-0 libgl1 libgomp1 libegl1
TEST_SYSTEM_PKGS := chromium fonts-dejavu-core
# Every dependency's version as last resolved and tested (`make lock` re-resolves them): a fresh
# machine installs what CI passed with, not whatever the registry holds that day. The same file
# is the build constraint (pip >= 25.3): the kernels compile with the pinned setuptools and Cython.
CONSTRAINTS := constraints.txt

.PHONY: bootstrap system-deps build-deps apt-packages test-system-deps venv install install-test serve test lint typecheck \
        model-store feature-audit model-audit bench bench-fit soak screenshots clean docker-build docker-check lock

# Installs the Debian packages named in $(1) that are missing (root or sudo). Another apt run
# (a fresh machine's unattended upgrades, a second make) holds apt's locks for a while, and
# `apt-get update` does not wait for its lock (DPkg::Lock::Timeout covers the install only):
# both steps are retried for up to 10 minutes before the target fails.
define apt_install
	@missing=""; for p in $(1); do \
	  dpkg-query -W -f='$${Status}' $$p 2>/dev/null | grep -q "install ok installed" || missing="$$missing $$p"; \
	done; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  SUDO=""; [ "$$(id -u)" -ne 0 ] && SUDO=sudo; \
	  for attempt in $$(seq 60); do \
	    $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq \
	      -o DPkg::Lock::Timeout=60 --no-install-recommends $$missing && exit 0; \
	    echo "apt-get failed (attempt $$attempt of 60; another apt run may hold its lock): retrying in 10 s"; \
	    sleep 10; \
	  done; \
	  exit 1; \
	fi
endef

system-deps:
	$(call apt_install,$(SYSTEM_LIBS))

# The install compiles the Cython kernels (app/pipeline/kernels): a C compiler and the Python
# headers, installed from Debian only when missing (a pyenv or python.org Python has its own
# headers; Debian's python3 needs python3-dev).
build-deps:
	@command -v gcc >/dev/null 2>&1 || $(MAKE) --no-print-directory apt-packages PKGS="gcc libc6-dev"
	@$(PYTHON) -c "import os, sys, sysconfig; sys.exit(not os.path.exists(os.path.join(sysconfig.get_paths()['include'], 'Python.h')))" \
	  || $(MAKE) --no-print-directory apt-packages PKGS="python3-dev"

apt-packages:
	$(call apt_install,$(PKGS))

# The viewer's browser test drives Debian's Chromium (no browser download at test time).
test-system-deps: system-deps
	$(call apt_install,$(TEST_SYSTEM_PKGS))

$(VENV)/bin/activate:
	$(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade 'pip>=25.3'

# Stamp files so that a changed pyproject.toml, setup.py or kernel source reinstalls (the
# install compiles app/pipeline/kernels/*.pyx with the machine's C compiler).
KERNEL_SOURCES := $(wildcard app/pipeline/kernels/*.pyx)
$(VENV)/.installed: pyproject.toml setup.py $(CONSTRAINTS) $(KERNEL_SOURCES) | $(VENV)/bin/activate
	$(PIP) install -q -c $(CONSTRAINTS) --build-constraint $(CONSTRAINTS) -e .
	touch $@

$(VENV)/.installed-test: pyproject.toml setup.py $(CONSTRAINTS) $(KERNEL_SOURCES) | $(VENV)/bin/activate
	$(PIP) install -q -c $(CONSTRAINTS) --build-constraint $(CONSTRAINTS) -e '.[test]'
	touch $@ $(VENV)/.installed

venv: $(VENV)/bin/activate
install: system-deps build-deps $(VENV)/.installed
install-test: test-system-deps build-deps $(VENV)/.installed-test
bootstrap: install-test

serve: install
	$(VENV)/bin/lidarseg serve --host $(HOST) --port $(PORT) --store $(STORE)

test: install-test
	$(VENV)/bin/ruff check app tests bench
	$(VENV)/bin/mypy app
	$(VENV)/bin/pytest -q

lint: install-test
	$(VENV)/bin/ruff check app tests bench
	$(VENV)/bin/ruff format --check app tests bench

typecheck: install-test
	$(VENV)/bin/mypy app

# Rebuild the default model_store/ from the shared data with the project's own code: fitted
# into a fresh folder (versions start at 1) that replaces the old one only when the fit succeeded.
# Single-threaded BLAS: the fits are then repeatable bit for bit (tests/test_model_store.py
# refits in the same environment and compares every file with the shipped store). The fits run
# on one Dask worker process per core (build_store --workers, default the usable cores); the
# bytes do not depend on how many.
FIT_ENV := OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1
model-store: install-test
	rm -rf $(STORE).new
	$(FIT_ENV) $(PY) -m app.fitting.build_store --data $(DATA) --store $(STORE).new
	rm -rf $(STORE) && mv $(STORE).new $(STORE)

# Refresh the README's screenshots (docs/img/) on purpose: the two viewer tests that take them,
# told to save them there. `make test` saves them in a temporary folder and leaves the tree alone.
screenshots: install-test
	LIDARSEG_SCREENSHOTS_DIR=$(CURDIR)/docs/img $(VENV)/bin/pytest -q tests/viewer \
	  -k "test_a_real_scan_is_segmented_drawn_and_counted and auto or test_report_page_renders_every_plot"

# How the fused model's feature sets were chosen: each candidate on the held-out blocks and
# across recordings/sensors (~15 minutes on 2 cores); writes bench/feature_audit.json.
feature-audit: install-test
	$(FIT_ENV) $(PY) -m app.fitting.feature_audit --data $(DATA) --out bench/feature_audit.json

# How the fused model's settings were checked: one changed at a time and two more seeds, on the
# same protocols (~35 minutes, one core); writes bench/model_audit.json.
model-audit: install-test
	$(FIT_ENV) $(PY) -m app.fitting.feature_audit --models --data $(DATA) --out bench/model_audit.json

bench: install-test
	$(PY) -m bench.run --data $(DATA) --out bench/results.json

# Streamed fused fits on 16 and 128 labelled scans (rotated copies of the real ones): peak RSS,
# scans per second on one core, 2 Dask workers against 1 (~10 minutes); bench/fit_results.json.
bench-fit: install-test
	$(PY) -m bench.fit_bench --data $(DATA) --store $(STORE) --out bench/fit_results.json

# No Docker engine runs on the development machines: docker-check validates the container files
# (structure, Makefile/Dockerfile drift, nginx config) without one; docker-build needs an engine.
docker-build:
	docker build -t lidarseg .

docker-check: install-test
	$(VENV)/bin/pytest -q tests/test_containers.py

# Bounded load test against a real server on loopback (8 clients x 60 s; a 4 x 8 s version runs
# inside `make test`): fails on any failed request or memory growth beyond noise.
soak: install-test
	$(PY) -m bench.soak --clients 8 --duration 60 --store $(STORE) --data $(DATA) --out bench/soak.json

# Re-resolves every dependency within pyproject.toml's ranges in a scratch venv and writes the
# versions to $(CONSTRAINTS); run `make test` on the result before committing it.
LOCK_VENV := .lock-venv
lock: build-deps
	rm -rf $(LOCK_VENV)
	$(PYTHON) -m venv $(LOCK_VENV)
	$(LOCK_VENV)/bin/pip install -q --upgrade pip
	$(LOCK_VENV)/bin/pip install -q '.[test]'
	{ sed -n '/^#/p' $(CONSTRAINTS); $(LOCK_VENV)/bin/pip freeze --all --exclude-editable | grep -vi -e '^lidarseg' -e '^pip=='; } > $(CONSTRAINTS).new
	mv $(CONSTRAINTS).new $(CONSTRAINTS)
	rm -rf $(LOCK_VENV) build

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
