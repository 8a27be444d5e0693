# pre-commit install   (then ruff runs on every commit; pre-commit run --all-files: the whole tree)
# The same checks as `python3 tasks.py test` runs first. The hooks install ruff from PyPI into
# pre-commit's own environment, pinned to the version the test environment was checked with;
# bump it together with the code it reformats.
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff check
        entry: ruff check --force-exclude
        language: python
        additional_dependencies: ["ruff==0.17.7"]
        types_or: [python, pyi]
        require_serial: true
      - id: ruff-format
        name: ruff format
        entry: ruff format --force-exclude
        language: python
        additional_dependencies: ["ruff==0.17.7"]
        types_or: [python, pyi]
        require_serial: true
