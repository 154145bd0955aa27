"""slicerd's pipeline: mesh intake -> objective -> optimizer -> slicer -> toolpaths -> writer.

One module per stage, small frozen records (:mod:`gcode.types`) passed forward, no stage
reaching back. Imports only itself: never :mod:`daemon` (the run loop, link or CLI).
"""

__version__ = "0.1.0"
