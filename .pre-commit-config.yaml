# pre-commit install   (then every commit runs these; CI runs the same checks in
# tests/test_quality.py and tests/test_imports.py)
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.7  # = the ruff pin in pyproject.toml (tests/test_quality.py checks it)
    hooks:
      - id: ruff-check
        args: [--fix]
      - id: ruff-format
  - repo: local
    hooks:
      - id: static-checks
        name: strict mypy on every package, import contract
        entry: python -m pytest -q -p no:cacheprovider tests/test_quality.py tests/test_imports.py
        language: system
        pass_filenames: false
        types: [python]
