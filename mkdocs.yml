# The documentation site: `.venv/bin/mkdocs serve` (http://127.0.0.1:8000), or `.venv/bin/mkdocs build --strict`
# (tests/test_docs.py): a broken link, anchor, image or included file fails the build.
site_name: transfusion-edge
site_description: CPU-first streaming prediction of human motion for human-robot collaboration cells
docs_dir: docs
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
markdown_extensions:
  - admonition
  - tables
  - attr_list
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:          # --8<-- "path": a repository file shown as it is (paths from the repository root)
      base_path: ["."]
      check_paths: true
validation:
  nav:
    omitted_files: info
    not_found: warn
    absolute_links: warn
  links:
    not_found: warn
    absolute_links: warn
    unrecognized_links: warn
    anchors: warn
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Connecting a mocap system: connecting-mocap.md
  - Checking the input: checking-input.md
  - Subscribing to predictions: subscribing.md
  - ROS 2: ros2.md
  - Planning around people: planning.md
  - Configuration: configuration.md
  - Operations: operations.md
  - Training and adapting: training.md
  - Model card: model-card.md
  - Results: results/index.md
  - Decisions: decisions/index.md
  - Architecture: architecture.md
  - Reference:
      - Cell configuration: reference/configuration.md
      - Messages: reference/messages.md
