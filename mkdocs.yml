site_name: jaxdem
site_description: Differentiable, vectorized discrete element method in JAX
docs_dir: docs
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
nav:
  - Home: index.md
  - Guide:
      - API and design: api.md
      - Contact model: model.md
      - Parameters: parameters.md
      - Self-gravity: gravity.md
      - Ensembles and gradients: gradients.md
      - Rubble piles: rubble_piles.md
      - Brazil nut: brazil_nut.md
      - Errors: errors.md
      - Performance: performance.md
  - Notebooks:
      - Quick start: notebooks/quickstart.ipynb
      - Shapes: notebooks/shapes.ipynb
      - Ensembles: notebooks/ensembles.ipynb
      - Calibration: notebooks/calibration.ipynb
      - Rubble piles: notebooks/rubble_piles.ipynb
      - Brazil nut: notebooks/brazil_nut.ipynb
  - API reference: reference.md
hooks:
  - docs/hooks.py  # Sphinx roles in docstrings shown as plain code
plugins:
  - search
  - mkdocs-jupyter:
      # shown as stored: the notebooks are committed with the outputs of their full
      # sizes (docs/index.md says how to render them again); the slow test job runs
      # all six with small sizes
      execute: false
      allow_errors: false
      include_source: true
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            docstring_options:
              warn_missing_types: false
              warn_unknown_params: false
            show_root_heading: true
            show_source: false
            members_order: source
markdown_extensions:
  - admonition
  - tables
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.arithmatex:
      generic: true
