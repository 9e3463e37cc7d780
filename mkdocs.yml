site_name: jslug
site_description: Differentiable incompressible SPH for liquid slugs accelerating through pipes, in JAX
repo_url: https://github.com/jslug/jslug
edit_uri: ""
strict: true
not_in_nav: |
  results/*.md
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.suggest
  palette:
    - scheme: default
      primary: indigo
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.details
  - pymdownx.arithmatex:
      generic: true
extra_javascript:
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: google
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            show_signature_annotations: false
            members_order: source
            filters: ["!^_"]
            heading_level: 2
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - User guide:
      - Scenes and the TOML reference: guide/scenes.md
      - Effects: guide/effects.md
      - Solver settings and presets: guide/solver.md
      - The command line: guide/cli.md
      - Outputs, HDF5 and ParaView: guide/outputs.md
      - Resuming long runs: guide/resume.md
      - The 1D models and the holdup coefficient: guide/holdup.md
      - The hybrid model: guide/hybrid.md
      - Bends, the Bozkus pipe and monitors: guide/bends.md
      - Sweeps: guide/sweeps.md
      - Gradients through whole runs: guide/gradients.md
      - Notebooks: guide/notebooks.md
  - Theory: theory.md
  - Validation: validation.md
  - Performance: performance.md
  - Known limitations: limitations.md
  - Architecture: architecture.md
  - API reference: reference/api.md
  - Changelog: changelog.md
