# `make run`: fresh machine -> .venv -> API + embedded worker on 127.0.0.1:8000 (dev key printed).
# `make test`: the same environment, then the whole suite; `make test-fast`: the tests below the
# integration stacks (under a minute). `make lint` / `make typecheck`: ruff, import-linter, mypy.
PYTHON ?= python3
VENV := .venv
STAMP := $(VENV)/.installed-stamp

.PHONY: run test test-fast lint typecheck lock openapi bench clean

# The lock (requirements.lock, with hashes) pins every package; the project itself goes on top, unpinned deps off.
$(STAMP): pyproject.toml constraints.txt requirements.lock
	test -x $(VENV)/bin/python || $(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install --quiet --disable-pip-version-check --require-hashes -r requirements.lock
	$(VENV)/bin/pip install --quiet --disable-pip-version-check --no-deps -e .
	$(VENV)/bin/python -c 'import SimpleITK, sys; sys.exit(0 if hasattr(SimpleITK, "ElastixImageFilter") else "SimpleITK lacks ElastixImageFilter: plain SimpleITK replaced SimpleITK-SimpleElastix")'
# Compiled numba kernels into ~/.cache/registrar/numba (or $NUMBA_CACHE_DIR): the first job after `make run`,
# on any data folder, loads them instead of spending a minute compiling (worker/kernels/__init__.py).
	$(VENV)/bin/registrar warm-up
	touch $@

run: $(STAMP)
	REGISTRAR_DEV=$${REGISTRAR_DEV:-1} $(VENV)/bin/registrar serve

test: $(STAMP)
	$(VENV)/bin/python -m pytest -q

test-fast: $(STAMP)
	$(VENV)/bin/python -m pytest -q -m "not integration and not slow" -p no:cacheprovider

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/lint-imports

# mypy over service/ and worker/; errors already in mypy-baseline.txt are tolerated, new ones fail.
typecheck: $(STAMP)
	$(VENV)/bin/mypy | $(VENV)/bin/mypy-baseline filter --allow-unsynced --hide-stats

# Regenerate requirements.lock after changing dependencies in pyproject.toml. pip-tools itself stays out of
# the lock (it needs a newer pip than a fresh venv has, which --require-hashes cannot upgrade).
lock: $(STAMP)
	$(VENV)/bin/pip install --quiet pip-tools
	$(VENV)/bin/pip-compile --quiet --generate-hashes --pip-args "--pre" --extra test --extra dev \
	    -c constraints.txt -o requirements.lock pyproject.toml

openapi: $(STAMP)
	$(VENV)/bin/registrar openapi --out openapi/openapi.json

bench: $(STAMP)
	$(VENV)/bin/python benchmarks/uploads.py
	$(VENV)/bin/python benchmarks/pet_ct.py
	$(VENV)/bin/python benchmarks/dsa_mra.py
	$(VENV)/bin/python benchmarks/viewer.py

clean:
	rm -rf $(VENV) data
