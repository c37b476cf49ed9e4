site_name: StereoUrban
site_description: Internet VR180 walking videos into a metric stereo navigation dataset, and a policy trained on it
docs_dir: docs
site_dir: build/site
strict: true
theme:
  name: material
  features: [navigation.sections, navigation.top, search.highlight, content.code.copy]
markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
exclude_docs: |
  generate.py
nav:
  - Overview: index.md
  - Command line: command-line.md
  - Manifest: manifest.md
  - Configuration: configuration.md
  - Stages:
      - Download: stages/download.md
      - Probe: stages/probe.md
      - Rectify: stages/rectify.md
      - Filter: stages/filter.md
      - Odometry: stages/odometry.md
      - Shard: stages/shard.md
  - Data formats:
      - Workspace: formats/workspace.md
      - Shard schema: reference/schema.md
      - Release and exchange: formats/release.md
  - Report: report.md
  - Policy and training: policy.md
  - Synthetic source: synthetic.md
  - Running on a cluster: cluster.md
  - Architecture: architecture.md
  - Testing: testing.md
  - Benchmarks: benchmarks.md
  - Configuration reference: reference/config.md
