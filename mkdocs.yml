# The documentation site: `make docs` builds it into site/ (`mkdocs build --strict`, also run by `make test`).
site_name: Visuomotor Correspondence
site_description: Record demonstrations, learn dense visual correspondence and visuomotor policies, inspect them.
docs_dir: docs
site_dir: site
strict: true
# The hook's own source is not a page.
exclude_docs: |
  hooks/
# Dated results pages are listed on results/index.md (newest first), not one by one in the navigation.
not_in_nav: |
  results/2*.md
hooks:
  - docs/hooks/reference.py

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
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences

# Results pages written by `vmc experiment table1` link each success map in the app that ran them
# (/api/v1/artifacts/N/download, served by `vmc serve` on that data folder): absolute, and not pages of this site.
validation:
  omitted_files: warn
  absolute_links: info
  unrecognized_links: warn
  anchors: warn

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Guide:
      - Architecture and concepts: guide/architecture.md
      - Teleoperation and recording: guide/teleoperation.md
      - Inspecting correspondence and rollouts: guide/inspection.md
      - Web dashboard: guide/dashboard.md
      - REST API: guide/rest-api.md
      - How the queue works: guide/queue.md
      - Scaling out: guide/scaling-out.md
      - Simulation: guide/simulation.md
      - Dense correspondence: guide/correspondence.md
      - Policies and evaluation: guide/policies.md
      - Episode store: guide/episode-store.md
      - The real arm over LCM: guide/real-robot.md
  - Reference:
      - Command line: reference/cli.md
      - Settings: reference/settings.md
      - Job kinds: reference/job-kinds.md
      - REST API: reference/rest-api.md
  - Results: results/index.md
