site_name: e2t
site_description: emg2pose sEMG and joint angles with MyoHand muscle controls, made and served
docs_dir: docs
site_dir: site
strict: true
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
theme:
  name: material
  font: false
  features:
    - navigation.sections
    - navigation.indexes
    - content.code.copy
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [python]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_if_no_docstring: false
            members_order: [__all__, source]
            filters: public
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: true
            heading_level: 2
markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.inlinehilite
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - User guide:
      - The source: source-format.md
      - Tendon controls: tendon.md
      - The joint map: joint-map.md
      - The store: store.md
      - Loading windows: loader.md
      - Training and the benchmark: models.md
      - The CLDM: cldm.md
      - Streaming: stream.md
      - Pictures: pictures.md
      - Viewing a session (Rerun): view.md
      - Distributed conversion: distributed.md
      - Measured figures: benchmarks.md
  - Reference:
      - reference/index.md
      - Command line: reference/cli.md
      - e2t: reference/e2t.md
      - e2t.source: reference/source.md
      - e2t.tendon: reference/tendon.md
      - e2t.hand: reference/hand.md
      - e2t.store: reference/store.md
      - e2t.convert: reference/convert.md
      - e2t.loader: reference/loader.md
      - e2t.learn: reference/learn.md
      - e2t.models: reference/models.md
      - e2t.stream: reference/stream.md
  - Design notes:
      - notes/index.md
      - The tendon loop: notes/tendon-loop.md
      - Left hands: notes/left-hand.md
      - Conversion workers: notes/conversion-workers.md
      - Conditioning measured input: notes/conditioning.md
      - Fitting the joint map: notes/joint-map-fit.md
      - Store codecs and chunks: notes/store-codecs.md
      - The fast layout: notes/fast-layout.md
      - 16 mantissa bits: notes/keep-bits.md
      - Exact replay: notes/exact-replay.md
      - The manifest is Parquet: notes/manifest-parquet.md
      - The loader's own reader: notes/two-readers.md
      - The networks: notes/networks.md
      - The store's lock: notes/store-lock.md
      - The same bits everywhere: notes/determinism.md
      - Synthetic EMG from one anatomy: notes/synthetic-anatomy.md
      - The mean start: notes/mean-start.md
      - The CLDM predicts v: notes/cldm-sampler.md
      - The streaming decoder: notes/stream-runner.md
      - int8 streaming: notes/stream-int8.md
      - Streaming latency: notes/stream-latency.md
      - The small TDS: notes/small-tds-batchnorm.md
      - The CPU preset: notes/cpu-preset.md
      - The CLDM at CPU scale: notes/cldm-cpu-scale.md
      - The house by stage: notes/house-by-stage.md
      - Parity with emg2pose: notes/emg2pose-parity.md
