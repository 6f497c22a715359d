# Local hooks only: every tool comes from the project's .venv (./scripts/test.sh or
# scripts/bootstrap.sh "test" installs them); pre-commit downloads nothing.
#   .venv/bin/pip install pre-commit && .venv/bin/pre-commit install
#   .venv/bin/pre-commit run --all-files
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: .venv/bin/ruff check --force-exclude
        language: system
        types_or: [python, pyi]
      - id: ruff-format
        name: ruff format --check
        entry: .venv/bin/ruff format --check --force-exclude
        language: system
        types_or: [python, pyi]
      - id: mypy
        name: mypy twin/ patients/ app/
        entry: .venv/bin/mypy twin/ patients/ app/
        language: system
        pass_filenames: false
        files: ^((twin|patients|app)/.*\.py|pyproject\.toml)$
      - id: architecture
        name: import contracts (tests/test_architecture.py, lint-imports)
        entry: env PYTHONPATH=. .venv/bin/python -m pytest -q -p no:cacheprovider tests/test_architecture.py
        language: system
        pass_filenames: false
        files: ^((twin|patients|app)/.*\.py|pyproject\.toml|tests/test_architecture\.py)$
