# The checks .ci/run makes before the tests, run on each commit: `pre-commit install` once in a
# clone (CONTRIBUTING.md). Local hooks use the project's own environment (the pinned ruff and mypy
# of `pip install -e ".[test]"`), so a commit is checked with exactly the versions CI uses.
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: ruff check --force-exclude
        language: system
        types_or: [python, pyi]
      - id: ruff-format
        name: ruff format --check
        entry: ruff format --check --force-exclude
        language: system
        types_or: [python, pyi]
      - id: mypy
        name: mypy (pyproject's [tool.mypy] files)
        entry: mypy
        language: system
        pass_filenames: false
        types_or: [python, pyi, toml]
