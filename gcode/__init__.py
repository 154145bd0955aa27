"""slicerd's pipeline: mesh intake -> objective -> optimizer -> slicer -> toolpaths -> writer.

One module per stage (a package where it has grown: :mod:`gcode.toolpaths`), small frozen
records (:mod:`gcode.types`) passed forward, no stage reaching back; the geometry the stages
share is :mod:`gcode.geometry` (it imports no stage), every tolerance :mod:`gcode.tolerances`.
Imports only itself: never :mod:`daemon` (the run loop, link or CLI).
"""

from pathlib import Path

__version__ = "0.1.0"

# the model shipped inside the package: a 20 mm cube, tilted (the quick start's sample)
SAMPLE_MODEL = Path(__file__).resolve().parent / "samples" / "tilted-cube.stl"
