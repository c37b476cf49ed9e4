"""The pipeline's stages: one module per stage, each exposing ``STAGE`` (see ``base.py`` for the
protocol); ``stereourban/runner/pipeline.py`` puts them in order."""
