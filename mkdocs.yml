# The documentation site: `mkdocs build --strict` (extra `docs`; tests/test_docs_build.py runs it) or `mkdocs serve`.
site_name: cavftc
site_description: Collaborative fault-tolerant control of CAVs at a non-signalized intersection
docs_dir: docs
site_dir: site
theme: mkdocs
nav:
  - Home: index.md
  - Results: results.md
  - Evaluation sweeps: evaluation.md
  - The learned set-point law: learned.md
  - Using it from Python: api.md
  - Configuration: configuration.md
  - The model: model.md
  - Design notes: design.md
  - Speed: speed.md
  - Module map: modules.md
validation:
  omitted_files: info  # the generated summaries of docs/<run>/ are pages the result pages link to
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
markdown_extensions:
  - tables
  - toc:
      permalink: true
