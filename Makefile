# fempic: `make test` and `make demo` each do all set-up first, idempotently (seconds when done).
#
# The numerical stack comes from Debian's packages (dolfinx 0.5, PETSc, gmsh 4.8, ...); .venv is
# a virtual environment over the system site-packages with fempic installed editable in it.

SHELL := /bin/bash
SYS_PYTHON := /usr/bin/python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.fempic-installed
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)

DEB_PACKAGES := python3-dolfinx-real python3-gmsh python3-petsc4py python3-mpi4py python3-numba \
	python3-meshio python3-scipy python3-matplotlib python3-tqdm python3-hypothesis \
	python3-pytest python3-venv gmsh
IMPORTS := import dolfinx, gmsh, petsc4py, mpi4py, numba, meshio, scipy, matplotlib, tqdm, hypothesis, pytest

# Open MPI refuses to run as root without these (CI runs as root).
export OMPI_ALLOW_RUN_AS_ROOT := 1
export OMPI_ALLOW_RUN_AS_ROOT_CONFIRM := 1

.PHONY: all setup system venv test demo clean

all: test

## system: the Debian packages (installed only when an import or the gmsh binary is missing)
system:
	@if ! $(SYS_PYTHON) -c "$(IMPORTS)" >/dev/null 2>&1 || ! command -v gmsh >/dev/null 2>&1 \
	    || ! $(SYS_PYTHON) -c "import ensurepip" >/dev/null 2>&1; then \
	  echo "make: installing Debian packages: $(DEB_PACKAGES)"; \
	  $(SUDO) apt-get update && \
	  DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y $(DEB_PACKAGES); \
	fi
	@# pytest-xdist (Debian's) runs the test files two at a time; without it they run one by one
	@$(SYS_PYTHON) -c "import xdist" >/dev/null 2>&1 || \
	  DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y python3-pytest-xdist \
	    >/dev/null 2>&1 || \
	  echo "make: python3-pytest-xdist could not be installed: the tests run serially"

## venv: .venv over the system site-packages, with fempic installed editable (stamp-guarded)
venv: system
	@test -x $(PY) || $(SYS_PYTHON) -m venv --system-site-packages $(VENV)
	@if [ ! -x $(VENV)/bin/fempic ] || [ ! -f $(STAMP) ] || [ pyproject.toml -nt $(STAMP) ] \
	    || [ "$$(cat $(STAMP))" != "$(CURDIR)" ]; then \
	  echo "make: installing fempic (editable) into $(VENV)"; \
	  if $(PY) -m pip install -q -e . --no-deps --no-build-isolation --no-index; then :; else \
	    echo "make: pip install -e failed; falling back to a .pth file and a wrapper script"; \
	    site=$$($(PY) -c "import sysconfig; print(sysconfig.get_paths()['purelib'])"); \
	    echo "$(CURDIR)" > "$$site/fempic-dev.pth"; \
	    printf '#!/bin/sh\nexec "%s" -m fempic "$$@"\n' "$(CURDIR)/$(PY)" > $(VENV)/bin/fempic; \
	    chmod +x $(VENV)/bin/fempic; \
	  fi; \
	  echo "$(CURDIR)" > $(STAMP); \
	fi

setup: venv

# the test files two at a time (a file's tests stay in one process: its fixtures are made once)
TEST_JOBS ?= 2

test: setup
	@if [ "$(TEST_JOBS)" -gt 1 ] && $(PY) -c "import xdist" >/dev/null 2>&1; then \
	  echo "$(PY) -m pytest -q -n $(TEST_JOBS) --dist loadfile tests"; \
	  $(PY) -m pytest -q -n $(TEST_JOBS) --dist loadfile tests; \
	else \
	  echo "$(PY) -m pytest -q tests"; $(PY) -m pytest -q tests; \
	fi

demo: setup
	$(PY) demos/cylinder.py

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis
