"""slicerd's pipeline: mesh intake -> objective -> optimizer -> slicer -> toolpaths -> writer.

One module per stage, small frozen records (:mod:`gcode.types`) passed forward, no stage
reaching back. Imports only itself: never :mod:`daemon` (the run loop, link or CLI).
"""

from pathlib import Path

__version__ = "0.1.0"

# the model shipped inside the package: a 20 mm cube, tilted (the quick start's sample)
SAMPLE_MODEL = Path(__file__).resolve().parent / "samples" / "tilted-cube.stl"
