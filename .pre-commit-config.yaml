# Habits that help: `pre-commit install --hook-type pre-commit --hook-type commit-msg` once.
# The hooks run the pinned tools from the repository's .venv (`pip install -e '.[test]'`),
# so they work offline and agree with .ci/run.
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
        entry: .venv/bin/ruff format --force-exclude
        language: system
        types: [python]
      - id: commit-subject
        name: commit subject at most 72 characters
        entry: .venv/bin/python .ci/check_commit_subject.py
        language: system
        stages: [commit-msg]
