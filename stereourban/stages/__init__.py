"""The pipeline's stages: one module per stage, each exposing ``STAGE`` (see ``base.py`` for the
protocol); ``stereourban/pipeline.py`` puts them in order."""
