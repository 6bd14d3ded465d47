"""landmark-mapper's application layer: traversal input, calibration, SfM (pycolmap), the build
pipeline, localization, evaluation and the ``lmap`` command line."""

__version__ = "0.1.0"
