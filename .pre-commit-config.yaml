# pre-commit install: ruff and mypy before each commit, with the versions and configuration CI uses
# (pyproject.toml: [tool.ruff], [tool.mypy]; mypy runs in the project's own environment, so that it sees the
# installed dependencies exactly as CI does).
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff check
        entry: ruff check --force-exclude
        language: system
        types: [python]
      - id: mypy
        name: mypy
        entry: mypy
        language: system
        types: [python]
        pass_filenames: false
