# The paper's settings (section 4.1), exactly:
#   k1 = 0.6, k2 = 0.4; layer thickness 0.07 .. 1.9 mm; GSO with 200 iterations,
#   population 20, initial head angle pi/4, a = round(sqrt(s + 1)) (s = 3 variables),
#   omega_max = pi / a^2, gamma_max = pi / (2 a^2).
# No Z snapping and no build-volume constraint: the paper has neither.
# objective.form: paper keeps eq. 1 (the default profile's objective is in seconds).
# Use: slicerd optimize MODEL --config config/paper.yaml
objective:
  form: paper   # eq. 1 exactly: Y = k1 dV + k2 T
  k1: 0.6
  k2: 0.4
  flat_tolerance_deg: 0.5
optimizer:
  iterations: 200
  population: 20
  seed: 1
  initial_head_angle_rad: 0.7853981633974483   # pi / 4
  head_constant_a: 0                            # 0 = round(sqrt(3 + 1)) = 2
  scrounger_fraction: 0.8
  seed_facet_normals: true
  polish: true
  fit_build_volume: false
  normal_bins: 12
printer:
  min_layer_height_mm: 0.07
  max_layer_height_mm: 1.9
  z_step_mm: 0.0
# G-code with the paper's profile stays as it was before supports: no supports, no bridges,
# a skirt (not the default profile's automatic brim).
support:
  enabled: "off"
  bridges: false
toolpaths:
  adhesion: skirt
