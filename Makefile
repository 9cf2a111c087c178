# `make run`: fresh machine -> .venv -> API + embedded worker on 127.0.0.1:8000 (dev key printed).
# `make test`: the same environment, then the whole suite.
PYTHON ?= python3
VENV := .venv
STAMP := $(VENV)/.installed-stamp

.PHONY: run test openapi bench clean

$(STAMP): pyproject.toml constraints.txt
	test -x $(VENV)/bin/python || $(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install --quiet --disable-pip-version-check -c constraints.txt -e '.[test]'
	$(VENV)/bin/python -c 'import SimpleITK, sys; sys.exit(0 if hasattr(SimpleITK, "ElastixImageFilter") else "SimpleITK lacks ElastixImageFilter: plain SimpleITK replaced SimpleITK-SimpleElastix")'
	touch $@

run: $(STAMP)
	REGISTRAR_DEV=$${REGISTRAR_DEV:-1} $(VENV)/bin/registrar serve

test: $(STAMP)
	$(VENV)/bin/python -m pytest -q

openapi: $(STAMP)
	$(VENV)/bin/registrar openapi --out openapi/openapi.json

bench: $(STAMP)
	$(VENV)/bin/python benchmarks/uploads.py
	$(VENV)/bin/python benchmarks/pet_ct.py
	$(VENV)/bin/python benchmarks/dsa_mra.py

clean:
	rm -rf $(VENV) data
