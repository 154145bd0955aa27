"""slicerd's pipeline: mesh intake -> objective -> optimizer -> slicer -> toolpaths -> writer."""

__version__ = "0.1.0"
