site_name: lmms
site_description: Large-scale minimalist multi-robot systems - adaptive division of labour (Jones & Mataric 2003)
docs_dir: docs
site_dir: build/site
strict: true
theme:
  name: material
  font: false
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
hooks:
  - docs/hooks.py
exclude_docs: |
  hooks.py
markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [build/api-src]   # laid out by docs/hooks.py (lmms.models, lmms.kernels)
          options:
            docstring_style: sphinx
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            heading_level: 3
            members_order: source
            show_signature_annotations: true
            separate_signature: true
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - Tutorials:
      - Reproduce the paper: tutorials/reproduce.md
      - Your first scenario: tutorials/first-scenario.md
      - Robot failures: tutorials/failures.md
      - Three tasks and a custom rule: tutorials/tasks.md
      - A scaling study: tutorials/scaling.md
      - A sweep on a Dask cluster: tutorials/sweep.md
  - How-to guides:
      - The camera and sensor noise: how-to/camera.md
      - Checkpoints and resume: how-to/checkpoints.md
      - Pictures and animations: how-to/pictures.md
      - Calibrate the well-mixed levels: how-to/calibrate.md
      - "Arenas: rectangles, polygons, walls and pillars": how-to/arenas.md
  - Reference:
      - Scenario fields: reference/scenario.md
      - Command line: reference/cli.md
      - Python API: reference/api.md
      - Result directories: reference/results.md
  - Explanation:
      - Architecture: explanation/architecture.md
      - Three levels of model: explanation/levels.md
      - "The mean-field model: derivation": explanation/mean-field.md
      - Modelling assumptions: explanation/assumptions.md
      - Reliability and bit-identity: explanation/reliability.md
      - Measured results: explanation/results.md
      - Performance: explanation/performance.md
      - Known limits: explanation/limits.md
