# The docs site: `make docs` builds it into site/ with `mkdocs build --strict` (no warning passes).
site_name: swaap
site_description: Red-teaming learned world models with SWAAP, stealthy world-model manipulation via data poisoning
docs_dir: docs
site_dir: site

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - CLI reference: cli.md  # generated at build time by scripts/cli_reference.py (a hook below)
  - Concepts: concepts.md
  - Fidelity and deviations: fidelity.md
  - Results: results.md
  - Benchmarks: benchmarks.md
  - Extending swaap: extending.md
  - API:
      - api/index.md
      - Environments: api/envs.md
      - World models: api/worldmodels.md
      - Data: api/data.md
      - Attacks: api/attacks.md
      - Fine-tuning, metrics, evaluation: api/finetune.md
      - Defenses: api/defenses.md
      - Experiment runner: api/runner.md
      - Victim zoo: api/zoo.md
      - Run directories, CLI flags: api/utils.md

# docs/results/ and docs/zoo/ hold the measured results and the zoo's curves that the pages link
# to: they are built (their tables as pages, the rest as files) but stay out of the navigation.
not_in_nav: |
  /results/
  /zoo/

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

hooks:
  - scripts/cli_reference.py

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.suggest

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: google  # swaap's docstrings have no sections; plain text renders as is
            extensions:
              - scripts/griffe_rst.py:RstToMarkdown
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            heading_level: 2
            members_order: source
            filters: ["!^_"]
            show_signature_annotations: true
            separate_signature: true
            merge_init_into_class: true

markdown_extensions:
  - admonition
  - tables
  - attr_list
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
