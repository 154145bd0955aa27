"""Profiles the end-to-end tests share."""

# A quick profile: few GSO iterations, a 0.8 mm nozzle with thick layers, one
# wall, no sparse infill (the bunny: ~5 s to slice, ~47k lines to print).
QUICK = """
optimizer:
  iterations: 5
  population: 6
printer:
  nozzle_diameter_mm: 0.8
  min_layer_height_mm: 0.56
  max_layer_height_mm: 0.6
  first_layer_height_mm: 0.4
toolpaths:
  perimeters: 1
  infill_percent: 0
  top_layers: 1
  bottom_layers: 1
  min_skin_thickness_mm: 0
"""
