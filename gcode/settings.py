"""Typed, frozen settings for every gcode stage.

Each section of a profile YAML maps onto one dataclass below. Bounds and
choices are declared next to the field with :func:`setting`; the loader in
``daemon.config`` reads them, so a new option is one line here and nowhere
else. Nothing in ``gcode`` ever sees a raw dict: stages receive these objects.

Units are in the names (``_mm``, ``_mm_s``, ``_deg``, ``_s``, ``_c``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any


def setting(default: Any, *, min: float | None = None, max: float | None = None,
            above: float | None = None, choices: tuple | None = None,
            doc: str = "") -> Any:
    """A dataclass field with the bounds the config loader enforces.

    ``min``/``max`` are inclusive, ``above`` is an exclusive lower bound,
    ``choices`` restricts strings to a set.
    """
    meta = {"min": min, "max": max, "above": above, "choices": choices, "doc": doc}
    if isinstance(default, (list, dict)):
        raise TypeError("mutable defaults are not allowed; use a tuple")
    return field(default=default, metadata=meta)


class SettingsError(ValueError):
    """A cross-field check failed; the message names the keys."""


@dataclass(frozen=True)
class PrinterSettings:
    name: str = setting("Generic Marlin 220x220x250", doc="shown in G-code headers")
    bed_x_mm: float = setting(220.0, above=0, max=2000)
    bed_y_mm: float = setting(220.0, above=0, max=2000)
    max_z_mm: float = setting(250.0, above=0, max=2000)
    nozzle_diameter_mm: float = setting(0.4, min=0.05, max=3.0)
    filament_diameter_mm: float = setting(1.75, min=0.5, max=5.0)
    filament_density_g_cm3: float = setting(1.24, above=0, max=20, doc="PLA 1.24")
    min_layer_height_mm: float = setting(0.08, above=0, max=5.0)
    max_layer_height_mm: float = setting(0.32, above=0, max=5.0)
    first_layer_height_mm: float = setting(0.2, above=0, max=5.0)
    z_step_mm: float = setting(0.04, min=0, max=1.0,
                               doc="layer heights are snapped to multiples of it; 0 disables")

    def check(self) -> None:
        if self.min_layer_height_mm > self.max_layer_height_mm:
            raise SettingsError(
                f"printer.min_layer_height_mm = {self.min_layer_height_mm} is above "
                f"printer.max_layer_height_mm = {self.max_layer_height_mm}")
        if self.z_step_mm > 0:
            lo = math.ceil(self.min_layer_height_mm / self.z_step_mm - 1e-9) * self.z_step_mm
            if lo > self.max_layer_height_mm + 1e-9:
                raise SettingsError(
                    f"printer.z_step_mm = {self.z_step_mm}: no multiple of it lies in "
                    f"[{self.min_layer_height_mm}, {self.max_layer_height_mm}] mm")


@dataclass(frozen=True)
class MeshSettings:
    max_facets: int = setting(5_000_000, min=1, doc="models with more facets are refused")
    max_file_size_mb: float = setting(512.0, above=0)
    merge_tolerance_mm: float = setting(1e-5, min=0, max=0.01,
                                        doc="vertices closer than this are one vertex")


@dataclass(frozen=True)
class ObjectiveSettings:
    k1: float = setting(0.6, min=0, doc="weight of the volume error (mm^3)")
    k2: float = setting(0.4, min=0, doc="weight of the layer count")
    flat_tolerance_deg: float = setting(
        0.5, min=0, max=10, doc="facets this close to a layer plane make no step (eq. 9)")

    def check(self) -> None:
        if self.k1 == 0 and self.k2 == 0:
            raise SettingsError("objective.k1 and objective.k2 are both 0: nothing to minimise")


@dataclass(frozen=True)
class OptimizerSettings:
    iterations: int = setting(200, min=1, max=100_000)
    population: int = setting(20, min=3, max=10_000)
    seed: int = setting(1, min=0)
    initial_head_angle_rad: float = setting(math.pi / 4, min=-10, max=10)
    head_constant_a: int = setting(
        0, min=0, max=1000, doc="a of eqs. 15/18; 0 means round(sqrt(dimensions + 1))")
    scrounger_fraction: float = setting(0.8, min=0, max=1)
    seed_facet_normals: bool = setting(True, doc="start members on the dominant facet normals")
    polish: bool = setting(True, doc="refine the best point locally on the exact objective")
    fit_build_volume: bool = setting(True, doc="directions whose part does not fit are infeasible")
    normal_bins: int = setting(
        24, min=0, max=400,
        doc="cube-map bins per axis for the fast objective inside the search; 0 = exact")


@dataclass(frozen=True)
class SlicerSettings:
    adaptive: bool = setting(False, doc="adaptive layer plan (the paper's AAD) instead of uniform")
    adaptive_area_deviation: float = setting(0.05, above=0, max=1)
    adaptive_area_threshold_mm2: float = setting(0.28, min=0)
    min_loop_area_mm2: float = setting(0.01, min=0, doc="smaller loops are dropped")
    gap_close_mm: float = setting(0.5, min=0, doc="open chains with a smaller gap are closed")
    measure_samples: int = setting(4, min=1, max=64,
                                   doc="cross-sections per layer for the measured volume error")


@dataclass(frozen=True)
class ToolpathSettings:
    perimeters: int = setting(2, min=0, max=50)
    extrusion_width_factor: float = setting(1.125, min=0.5, max=3,
                                            doc="extrusion width = factor x nozzle")
    infill_percent: float = setting(20.0, min=0, max=100)
    infill_pattern: str = setting("grid", choices=("rectilinear", "grid"))
    top_layers: int = setting(4, min=0)
    bottom_layers: int = setting(3, min=0)
    min_skin_thickness_mm: float = setting(0.7, min=0)
    print_speed_mm_s: float = setting(60.0, above=0)
    travel_speed_mm_s: float = setting(150.0, above=0)
    first_layer_speed_mm_s: float = setting(25.0, above=0)
    retract_length_mm: float = setting(0.8, min=0)
    retract_speed_mm_s: float = setting(35.0, above=0)
    z_hop_mm: float = setting(0.0, min=0)
    adhesion: str = setting("skirt", choices=("skirt", "brim", "none"))


@dataclass(frozen=True)
class GcodeSettings:
    nozzle_temp_c: float = setting(210.0, min=0, max=450)
    first_layer_nozzle_temp_c: float = setting(215.0, min=0, max=450)
    bed_temp_c: float = setting(60.0, min=0, max=150)
    first_layer_bed_temp_c: float = setting(60.0, min=0, max=150)
    relative_e: bool = setting(False, doc="M83 instead of M82")
    max_acceleration_mm_s2: float = setting(1000.0, above=0)
