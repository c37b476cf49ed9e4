"""StereoUrban: Internet VR180 walking videos -> a metric stereo navigation dataset."""

__version__ = "0.1.0"
