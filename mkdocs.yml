# The documentation site: `pip install -e ".[docs]"`, then `mkdocs serve` (http://127.0.0.1:8000)
# or `mkdocs build --strict` (into site/). Building executes the notebooks (docs/notebooks/*.py), so their
# pages show their outputs and plots; OED_DOCS_EXECUTE=false renders them as stored. .ci/run builds it.
site_name: oed
site_description: Optimal experiment design for PDE systems with mobile sensors and actuators
docs_dir: docs
site_dir: site
strict: true
validation:
  nav:
    omitted_files: warn  # a page of docs/ missing from the nav fails the strict build
hooks:
  - mkdocs_hooks.py

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy

nav:
  - Home: index.md
  - Tutorial: tutorial-sensor-trajectories.md
  - Notebooks:
      - "1. The Fisher information and the criteria": notebooks/01_fisher_information.py
      - "2. Static against mobile sensors": notebooks/02_static_vs_mobile.py
      - "3. Mobile actuators and Table 1": notebooks/03_mobile_actuators.py
      - "4. The online loop and the Cramer-Rao bound": notebooks/04_online_loop.py
      - "5. Writing a plugin": notebooks/05_writing_a_plugin.py
  - Guide:
      - Case files: case-files.md
      - Architecture: architecture.md
      - Writing a plugin: plugins.md
      - Mobile actuators: actuators.md
      - Certificates: certificates.md
      - Robust designs: robust.md
      - The online experiment: online.md
      - Studies on Dask: studies.md
      - Finite elements: fem.md
      - Grid convergence: convergence.md
      - Benchmarks: benchmarks.md
  - API reference:
      - Overview: api/index.md
      - "oed and oed.api": api/api.md
      - "Models and geometry": api/model.md
      - "Sensors, FIM and criteria": api/fim.md
      - "Problems, planners and results": api/design.md
      - "The online experiment": api/online.md
      - "Plugins and hooks": api/plugins.md
      - "Errors": api/errors.md

plugins:
  - search
  - mkdocs-jupyter:
      include: ["notebooks/*.py"]
      # every notebook runs when the site is built: its outputs and plots are on the page (OED_DOCS_EXECUTE=false
      # renders them as stored, for a quick look at the other pages)
      execute: !ENV [OED_DOCS_EXECUTE, true]
      allow_errors: false    # a cell that raises (a check that fails) stops the build
      cache: false           # never a stored result of an earlier build: the page shows what this code computes
      include_source: true
  - mkdocstrings:
      handlers:
        python:
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            members_order: source
            heading_level: 2

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
