site_name: wsl-gym
site_description: A Gymnasium environment for learning what a robot should ask a human to label.
docs_dir: docs
site_dir: build/site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.details
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            show_source: false
            docstring_style: google
            show_root_heading: true
            heading_level: 2
            merge_init_into_class: true
validation:
  omitted_files: info
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Guide:
      - Scenarios and the synthetic world: scenarios.md
      - Features: features.md
      - The on-line detector: detector.md
      - CIV: civ.md
      - The environment: environment.md
      - Baselines and the benchmark: benchmark.md
      - Learned agents and the zoo: agents.md
      - Checking an env in pytest: testing.md
      - Disk and caches: caches.md
  - Speed: speed.md
  - Reproducibility across machines: reproducibility.md
  - Running on Ray: ray.md
  - Results: results/index.md
  - API reference: api.md
