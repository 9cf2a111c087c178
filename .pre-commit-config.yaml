# Hooks run from the project's own .venv (`make` creates it): nothing is downloaded at commit time.
# Install once with `.venv/bin/pre-commit install`.
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: .venv/bin/ruff check --force-exclude
        language: system
        types: [python]
      - id: ruff-format
        name: ruff format
        entry: .venv/bin/ruff format --force-exclude --check
        language: system
        types: [python]
      - id: import-linter
        name: import-linter (layers)
        entry: .venv/bin/lint-imports
        language: system
        pass_filenames: false
        types: [python]
      - id: mypy
        name: mypy (against mypy-baseline.txt)
        entry: make -s typecheck
        language: system
        pass_filenames: false
        types: [python]
      - id: openapi
        name: openapi/openapi.json matches the app
        entry: bash -c '.venv/bin/registrar openapi | cmp -s - openapi/openapi.json || { echo "run make openapi"; exit 1; }'
        language: system
        pass_filenames: false
        files: ^(service|worker)/
