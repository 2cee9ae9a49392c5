site_name: DoSAC
site_description: DoSAC and its baselines as CleanRL-style single-file scripts, with confounders whose bias can be measured
docs_dir: docs
site_dir: site
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
hooks:
  - docs/hooks.py
exclude_docs: |
  hooks.py
  __pycache__/
# the committed reports (docs/hooks.py adds them) are reached through the results page's links
not_in_nav: |
  /results/**
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
markdown_extensions:
  - tables
  - toc:
      permalink: true
  - admonition
  - pymdownx.superfences
nav:
  - Home: index.md
  - The scripts: scripts.md
  - DoSAC, its flaws and variants: dosac.md
  - Flags: flags.md
  - Confounders and history: confounders.md
  - Evaluation protocol: evaluation.md
  - "The known-answer environment": lq.md
  - Sweeps, SLURM, resuming: sweeps.md
  - Speed and precision: speed.md
  - Results: results.md
  - Testing: testing.md
  - Known limits: limits.md
