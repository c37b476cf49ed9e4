"""Exports of a workspace into the files other tools read (``stereourban export``)."""
