# The documentation site: `make docs` (mkdocs build --strict, offline: no plugin downloads
# anything). The API reference is generated from the docstrings by mkdocstrings; the home
# page is README.md (tools/mkdocs_hooks.py), so there is no second copy of either.
site_name: lsdtorch
site_description: Provably convergent motion policies from demonstrations (LSD-IQP in PyTorch)
site_url: https://lsdtorch.github.io/lsdtorch/
repo_url: https://github.com/lsdtorch/lsdtorch
repo_name: lsdtorch/lsdtorch
edit_uri: ""
copyright: BSD-3-Clause
strict: true

theme:
  name: material
  font: false          # no Google Fonts: the site reads offline
  features:
    - navigation.sections
    - navigation.top
    - navigation.indexes
    - content.code.copy
    - search.highlight

hooks:
  - tools/mkdocs_hooks.py

nav:
  - Home: index.md
  - Guides:
      - Tutorial: tutorial.md
      - Method: method.md
      - Drop-in stabilizer: stabilizer.md
      - Obstacles: obstacles.md
      - Robots: robot.md
      - Orientation: orientation.md
      - Checkpoints: checkpoints.md
      - Bad input and budgets: robustness.md
      - Benchmarks: benchmarks.md
      - Architecture: architecture.md
  - API reference:
      - api/index.md
      - Models: api/models.md
      - Learning: api/learn.md
      - Checks: api/check.md
      - Data sets: api/datasets.md
      - Obstacles: api/obstacles.md
      - Robot: api/robot.md
      - Pick and place: api/experiments.md
      - Simulation: api/sim.md
      - Control: api/control.md
      - Baselines: api/baselines.md
      - Benchmark: api/bench.md
      - Export: api/export.md
      - Checkpoints: api/checkpoint.md
      - Plotting: api/plotting.md
      - Command line: api/cli.md
      - Errors: api/exceptions.md
  - Changelog: changelog.md

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

plugins:
  - search
  - autorefs
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: numpy
            docstring_section_style: table
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_root_toc_entry: true
            show_submodules: false
            show_signature_annotations: true
            separate_signature: true
            signature_crossrefs: true
            merge_init_into_class: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2
            show_symbol_type_heading: true
            show_symbol_type_toc: true
