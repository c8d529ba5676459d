site_name: ctr_jax
site_description: Differentiable, batched equilibria of loaded concentric-tube robots in JAX
repo_name: ctr_jax
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Concepts and conventions: concepts.md
  - Guides:
      - Solving and loads: guides/solving.md
      - Derivatives: guides/derivatives.md
      - Stability and snapping: guides/stability.md
      - Sweeps and grids: guides/sweeps.md
      - Several devices and hosts: guides/devices.md
      - Inverse kinematics and control: guides/inverse-kinematics.md
      - Tip-force estimation: guides/force-estimation.md
      - Calibration: guides/calibration.md
      - Tube design: guides/design.md
      - Command line and robot files: guides/cli.md
  - Benchmarks: benchmarks.md
  - Architecture: architecture.md
  - FAQ: faq.md
  - Development: development.md
  - Changelog: changelog.md
  - API reference:
      - Model and inputs: api/model.md
      - Solving: api/solving.md
      - Stability and energy: api/stability.md
      - Derivatives: api/derivatives.md
      - Sweeps: api/sweeps.md
      - Inverse problems: api/inverse.md
      - Design: api/design.md
      - Robot files: api/robot-files.md
      - Plotting: api/plotting.md
      - Datasets: api/datasets.md
  - Experiments:
      - Overview: experiments.md
      - Calibration on real data: calibrate_comet.md
markdown_extensions:
  - admonition
  - mdx_breakless_lists
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: null
            show_root_heading: true
            show_root_full_path: false
            show_source: false
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
