site_name: v2c-data
site_description: Build, pre-annotate, review and export video -> robot-command datasets.
repo_name: v2c-data
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  hooks/
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
  not_found: warn

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.details
  - mkdocs-click

hooks:
  - docs/hooks/generated.py

plugins:
  - search
  - autorefs
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            extensions:
              - docs/hooks/doctest_blocks.py:DoctestBlocks
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            filters: ["!^_"]
            heading_level: 3

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Guides:
      - SSv2 splits: guides/ssv2.md
      - Self-recorded videos: guides/self-recorded.md
      - Pre-annotation and detectors: guides/pre-annotation.md
      - Review, keys and team review: guides/review.md
      - The closed loop: guides/loop.md
      - Export and evaluation: guides/export-evaluate.md
      - TSM training: guides/training.md
      - Scale-out on Ray: guides/ray.md
      - Proposals: guides/proposals.md
      - Other tools' formats: guides/interop.md
  - Reference:
      - Command line: reference/cli.md
      - Python API: reference/api.md
      - Workspace and schemas: reference/workspace.md
  - Benchmarks:
      - Overview: benchmarks/index.md
      - Real footage: benchmarks/real.md
      - Object names: benchmarks/names.md
      - Realistic runs: benchmarks/realistic.md
      - Review: benchmarks/review.md
  - Design: design.md
