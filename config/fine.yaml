# Fine profile: the default profile with the quality knob turned up 4x, so thin layers
# (h* scales as 1 / sqrt(quality): half the default's layer height, within the printer's
# 0.08 mm minimum). Everything else is the default. See docs/orientation.md.
# Use: slicerd optimize MODEL --config fine
objective:
  form: printable
  quality_s_mm3: 60.0   # print seconds worth 1 mm^3 less surface error (default 15)
