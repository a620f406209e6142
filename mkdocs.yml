site_name: geotiles + g2cl
site_description: Precise UAV self-positioning from remote-sensing imagery
docs_dir: docs
site_dir: site
strict: true
repo_name: geotiles-g2cl
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
nav:
  - Home: index.md
  - Tutorial: tutorials/quickstart.ipynb
  - Guides:
      - Make a dataset: guides/dataset.md
      - UAV views: guides/views.md
      - Train: guides/train.md
      - Evaluate: guides/evaluate.md
      - Position: guides/position.md
      - Data safety: guides/data-safety.md
      - Pipelines: guides/pipelines.md
      - The base model: guides/base-model.md
      - Scale: guides/scale.md
      - A 100M-tile gallery: guides/gallery-100m.md
  - Results:
      - Headline results: results/index.md
      - Robust training: results/robust.md
      - The ablation: results/ablation.md
      - Registration: results/registration.md
      - Tracking: results/tracking.md
      - Speed: results/speed.md
      - Whole regions: results/regions.md
      - Zero-shot: results/zeroshot.md
      - Benchmark files: results/files/README.md
  - Reference:
      - Command line: reference/cli.md
      - Python API: reference/api/index.md
      - geotiles: reference/api/geotiles.md
      - g2cl: reference/api/g2cl.md
      - g2cl.model: reference/api/model.md
      - g2cl.search: reference/api/search.md
      - g2cl.train: reference/api/train.md
      - g2cl.position: reference/api/position.md
      - g2cl.evaluation: reference/api/evaluation.md
      - g2cl.deploy: reference/api/deploy.md
      - g2cl.pipeline: reference/api/pipeline.md
hooks:
  - docs/hooks.py
exclude_docs: |
  hooks.py
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
not_in_nav: |
  /results/files/*.md
watch:
  - geotiles
  - g2cl
  - benchmarks/results
  - notebooks
markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
  - mkdocs-click
plugins:
  - search
  - mkdocs-jupyter:
      include: ["*.ipynb"]
      execute: false
      include_source: true
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: null
            show_source: false
            show_root_heading: true
            show_submodules: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2
