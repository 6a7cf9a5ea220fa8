# The docs site. MkDocs looks for this file at the repository root (it is the project's anchor) and
# reads the pages from docs/. Build with `mkdocs build --strict`; tests/test_docs.py does.
site_name: lerobot-onestep
site_description: onestep_flow, a LeRobot policy plugin for one-step (1 NFE) generative visuomotor control
docs_dir: docs
theme:
  name: mkdocs

nav:
  - Home: index.md
  - Quickstart: quickstart.md
  - Method: method.md
  - Configuration: configuration.md
  - Benchmarks: benchmarks.md
  - Experiments: experiments.md
  - SO-101: so101.md
  - Reliability: reliability.md

# configuration.md is generated from OneStepFlowConfig at build time; includes.py fills the
# include/citation markers.
hooks:
  - docs/hooks/config_reference.py
  - docs/hooks/includes.py

exclude_docs: |
  hooks/

markdown_extensions:
  - admonition
  - tables
  - fenced_code
  - toc:
      permalink: true

validation:
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
