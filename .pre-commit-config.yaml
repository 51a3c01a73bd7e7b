# pre-commit install: ruff's lint and format on every commit (the same checks .ci/run makes)
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.5
    hooks:
      - id: ruff
      - id: ruff-format
