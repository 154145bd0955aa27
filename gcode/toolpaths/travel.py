"""Travel: which travels retract (those that leave the part, or without combing the long ones)."""

from __future__ import annotations

import numpy as np
import shapely
from shapely.geometry.base import BaseGeometry

from gcode.settings import ToolpathSettings
from gcode.tolerances import ZERO_LENGTH_MM
from gcode.types import ExtrusionPath, LayerToolpaths


def _retract_flags(paths: list[ExtrusionPath], region: BaseGeometry, settings: ToolpathSettings,
                   previous: LayerToolpaths | None) -> list[bool]:
    """Retract before the travel to each path when it leaves the part (``region``) or, without
    ``combing``, when it is longer than ``retract_min_travel_mm``; with
    ``retract_layer_change`` the travel from the previous layer too."""
    if not paths:
        return []
    starts = np.array([p.points[0] for p in paths])
    ends = np.empty_like(starts)
    if len(paths) > 1:
        ends[1:] = [p.points[-1] for p in paths[:-1]]
    if previous is not None and previous.paths:
        ends[0] = previous.paths[-1].points[-1]
    else:
        ends[0] = starts[0]  # the first travel of the print: nothing to retract yet
    length = np.hypot(*(starts - ends).T)
    flags = (length > settings.retract_min_travel_mm) & (not settings.combing)
    short = np.flatnonzero(~flags & (length > ZERO_LENGTH_MM))
    if len(short) and not region.is_empty:
        shapely.prepare(region)
        travel = shapely.linestrings(np.stack([ends[short], starts[short]], axis=1))
        leaves = ~shapely.covers(region, travel)
        flags[short[leaves]] = True
    if settings.retract_layer_change and previous is not None and previous.paths:
        flags[0] = True                 # the layer change
    return [bool(f) for f in flags]
