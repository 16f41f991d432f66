# The same linters `make test` runs, on each commit: `pre-commit install` once
# (pip install pre-commit). Every hook runs the project's own pinned tools.
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff check
        entry: .venv/bin/ruff check --force-exclude
        language: system
        types: [python]
      - id: ruff-format
        name: ruff format
        entry: .venv/bin/ruff format --check --force-exclude
        language: system
        types: [python]
      - id: mypy
        name: mypy
        entry: .venv/bin/mypy app worker ml bench
        language: system
        pass_filenames: false
        types: [python]
      - id: biome
        name: biome lint (frontend/js)
        entry: npx --no-install biome lint
        language: system
        pass_filenames: false
        files: ^frontend/js/.*\.js$
