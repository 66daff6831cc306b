# The documentation site: `python -m mkdocs build --strict` (tests/test_docs.py runs it).
site_name: replaybuf
site_description: Fast, safe experience replay buffers for reinforcement learning.
docs_dir: docs
theme:
  name: readthedocs
nav:
  - Tour: index.md
  - Migrating from Tianshou: migration.md
  - File format: file-format.md
  - Concurrency: concurrency.md
  - Benchmarks: benchmarks.md
  - Architecture: architecture.md
  - API reference:
      - api/index.md
      - Batch: api/batch.md
      - Buffers: api/buffers.md
      - Sampling: api/sampling.md
      - Rate limiting: api/limiter.md
      - Collector: api/collector.md
      - Files, datasets and errors: api/io.md
      - Segment tree: api/segtree.md
      - Stable-Baselines3: api/sb3.md
      - Tianshou: api/tianshou.md
      - Ray: api/ray.md
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
markdown_extensions:
  - admonition
  - tables
  - fenced_code
  - toc:
      permalink: true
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
            # Sphinx roles in docstrings become links (or code): docs_ext/sphinx_roles.py.
            extensions:
              - docs_ext/sphinx_roles.py:SphinxRoles
            docstring_style: numpy
            docstring_options:
              # Parameters are annotated in the signatures; names the signature
              # lacks still warn (they are documentation gone stale).
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            heading_level: 2
            members_order: source
            filters: ["!^_"]
            separate_signature: true
            show_signature_annotations: true
            merge_init_into_class: true
            show_if_no_docstring: false
