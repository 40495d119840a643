# The documentation site: `make docs` (or `mkdocs build --strict`) builds it into site/, offline.
# Needs the docs extra: pip install -e '.[docs]'. Pages under docs/; the CLI reference and the
# preset tables are generated from the code at build time by docs/hooks.py, which also turns the
# equations (found by pymdownx.arithmatex) into MathML: no script, nothing fetched from the network.
site_name: pointenet
site_description: PointeNet point cloud analysis (MGE, MLGA, MAA, DSE) in pure PyTorch
copyright: Copyright &copy; the pointenet authors, MIT licence

docs_dir: docs
site_dir: site
strict: true
validation:              # with strict: a broken link or anchor fails the build
  omitted_files: info    # pages not in nav are built, but only reported
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
exclude_docs: |
  hooks.py
hooks:
  - docs/hooks.py

theme:
  name: material
  font: false            # no web fonts: the site works offline
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
  palette:
    - scheme: default
      primary: teal
      toggle:
        icon: material/brightness-7
        name: dark mode
    - scheme: slate
      primary: teal
      toggle:
        icon: material/brightness-4
        name: light mode

markdown_extensions:
  - admonition
  - attr_list
  - def_list
  - footnotes
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.arithmatex:  # marks the equations; docs/hooks.py converts them to MathML
      generic: true
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            heading_level: 2
            members_order: source
            filters: ["!^_"]
            separate_signature: true
            show_signature_annotations: true
            signature_crossrefs: false
            merge_init_into_class: true

nav:
  - Home: index.md
  - Installation: installation.md
  - Concepts: concepts.md
  - Tasks:
      - Shape classification: tasks/classification.md
      - Part segmentation: tasks/part-segmentation.md
      - 3D object detection: tasks/detection.md
      - KITTI data: kitti-data.md
      - KITTI evaluation: kitti-eval.md
      - OpenPCDet adapter: openpcdet.md
  - Tutorials: tutorials.md
  - Data formats and layouts: data.md
  - Command line: cli.md
  - Configuration and presets: configuration.md
  - Performance: performance.md
  - Results: results.md
  - Detection results: detection-results.md
  - Model cards:
      - modelnet10: model-cards/modelnet10.md
      - det-sim: model-cards/det-sim.md
  - Paper notes: paper-notes.md
  - API reference:
      - pointenet.ops: api/ops.md
      - pointenet.nn: api/nn.md
      - pointenet.models: api/models.md
      - pointenet.data: api/data.md
      - pointenet.tasks and metrics: api/tasks-metrics.md
      - pointenet.engine: api/engine.md
  - Changelog: changelog.md
