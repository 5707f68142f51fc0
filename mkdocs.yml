# The documentation site: `mkdocs serve` (live, http://127.0.0.1:8000) or `mkdocs build --strict`
# (into site/: its pages open from the disk, site/index.html; the search needs a server, e.g.
# python3 -m http.server -d site). Needs the docs extra: pip install -e ".[docs]" (the dev extra
# has it). Nothing is fetched at build time or when a page is read: no fonts from a CDN, no
# social cards, no privacy or offline plugin (it loads a script from a CDN), no external link
# checks; the search is the built-in one, in the browser.
site_name: hbrl
site_description: >-
  Hybrid Belief-Reinforcement Learning: LGCP belief and PathMI exploration warm-starting SAC for
  multi-UAV exploration
docs_dir: docs
site_dir: site
use_directory_urls: false  # the built site opens from the file system too (site/index.html)
strict: true

theme:
  name: material
  font: false  # the system's fonts: nothing is loaded from Google Fonts
  features:
    - navigation.sections
    - navigation.top
    - search.highlight
    - content.code.copy
  palette:
    - scheme: default
      toggle:
        icon: material/brightness-7
        name: dark mode
    - scheme: slate
      toggle:
        icon: material/brightness-4
        name: light mode

nav:
  - Home: index.md
  - Guide:
      - The model: model.md
      - "Phase 2: training": training.md
      - Deploying and watching: deploy.md
      - Sweeps: sweep.md
      - Metrics and report: report.md
      - The oracle: oracle.md
      - Architecture: architecture.md
  - Results:
      - Reproduction: results.md
      - Benchmarks: benchmarks.md
  - API reference:
      - The model: api/model.md
      - Phase 1 and the planners: api/phase1.md
      - "Phase 2: training": api/phase2.md
      - Deploying and watching: api/deploy.md
      - Results: api/results.md

# the exported results (CSV, figures, their reports) are files the pages link to, not pages
exclude_docs: |
  results/raw/**/*.md

# --strict fails on a link to a missing page, file or anchor; a link to a folder (results/raw/)
# is left as is: it browses on GitHub and in a local site/
validation:
  omitted_files: warn
  absolute_links: warn
  not_found: warn
  anchors: warn
  unrecognized_links: info

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight:
      use_pygments: true
  - pymdownx.inlinehilite
  - pymdownx.details

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [python]
          options:
            docstring_style: google
            docstring_options:  # several names on one Args line; the types are the annotations
              warn_unknown_params: false
              warn_missing_types: false
            filters: public
            show_root_heading: true
            show_root_full_path: true
            show_source: false
            members_order: source
            heading_level: 2
            show_signature_annotations: true
            separate_signature: true
            merge_init_into_class: true
