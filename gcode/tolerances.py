"""Every tolerance of the pipeline, named once (as trimesh keeps one ``tol``).

A tolerance is the amount below which a quantity counts as zero, two count as equal, or a
point counts as lying on something. Each name says what it is for; its suffix is its unit:
``_MM`` (mm), ``_MM2`` (mm^2), ``_S`` (s), ``_DEG`` / ``_RAD`` (an angle), ``_REL`` (a fraction of the
quantity the comment names); no suffix: a pure number. Two equal values that mean different
things have different names, so that one can change without the other.

These are not settings: what a user may tune (``slicer.precision_grid_mm``,
``toolpaths.repair_grid_mm``, ``mesh.merge_tolerance_mm``, ...) is in :mod:`gcode.settings`.
Tuning constants of one algorithm (a step size, a count) stay in their module.

Imports nothing, so every module may use it: the settings, the stages, and the compiled loops
of :mod:`gcode.kernels` (numba reads a module's float globals as constants).
"""

# --- lengths and heights (mm) -------------------------------------------------------------

ZERO_LENGTH_MM = 1e-9        # a segment, travel, move, span or gap at most this long has none
DIVISOR_FLOOR_MM = 1e-12     # a length that is divided by is at least this (a zero-length
                             # line's direction comes out 0, not NaN)
SAME_POINT_MM = 1e-3         # points nearer than this are one point in the G-code (it writes
                             # X and Y to 0.001 mm)
SAME_WIDTH_MM = 1e-9         # line widths nearer than this are one width
COLLINEAR_MM = 1e-6          # two lines nearer than this across their direction are on one
                             # line, not neighbours to join
DOT_LENGTH_MM = 1e-6         # a centre line at most this long is a dot, not a line
TOUR_GAIN_MM = 1e-9          # a 2-opt reversal is taken when it saves more travel than this
BUILD_VOLUME_MM = 1e-6       # a placed part or a path may pass the bed's edges or the
                             # printer's max z by this (rounding of the placement)
MAX_Z_CANDIDATE_MM = 1e-9    # the optimizer's build-volume rule: a direction whose height
                             # passes max z by at most this fits
ON_BED_Z_MM = 1e-9           # a layer whose bottom is at most this high lies on the bed
SKIN_THICKNESS_MM = 1e-9     # a skin window this much thinner than min_skin_thickness_mm is
                             # thick enough (sums of layer heights round)
SUPPORT_GAP_MM = 1e-6        # a layer whose top is up to this less than z_distance_mm below a
                             # layer's bottom still leaves that gap: it tops the support there
LAYER_HEIGHT_FIT_MM = 1e-9   # a multiple of z_step this much above max_layer_height_mm lies
                             # within the printer's layer heights
SECTION_OFFSET_MM = 1e-3     # the adaptive plan's sections are taken at most this far inside a
                             # layer (and at most 1 % of a z step), off a facet on its boundary
FACE_ON_BED_MM = 1e-4        # a flat face whose plane is this near the part's extreme along its
                             # normal lies on the bed

# --- areas (mm^2) -------------------------------------------------------------------------

NOISE_AREA_MM2 = 1e-6        # a polygon of the toolpaths' geometry smaller than this is noise
ZERO_AREA_MM2 = 1e-12        # a sliced loop or hole smaller than this has no area (the union of
                             # the winding cells leaves specks of 1e-28 mm^2)
SLIVER_AREA_MM2 = 1e-3       # an overhang or support piece smaller than this is noise of the
                             # offsets
PARALLEL_CROSS_MM2 = 1e-12   # two segments whose direction vectors' cross product is at most
                             # this are parallel: they do not cross

# --- times (s) ---------------------------------------------------------------------------

ZERO_DURATION_S = 1e-9       # a print time that is divided by is at least this (an empty
                             # program's progress is 0 %, not a division by zero)

# --- fractions and pure numbers -----------------------------------------------------------

LAYER_TIME_MARGIN_REL = 1e-3 # a layer slowed to the minimum layer time aims this fraction above it
                             # (PrusaSlicer's 1.001), so the G-code's rounding cannot take it below
ROUND_DOWN_STEPS = 1e-6      # a value within this many steps under a whole step rounds down onto it
PLAN_HEIGHT_REL = 1e-9       # layer plans: heights within this fraction of the part's height
                             # (of 1 mm at least) are equal
Z_STEP_REL = 1e-9            # a layer height within this fraction of a z step of a multiple of
                             # the step is that multiple
MESH_SIZE_REL = 1e-9         # a length below this fraction of a mesh's largest extent is zero
                             # (an area: its square; a volume: its cube); points within it of
                             # a hull plane lie on it
EQUAL_AREA_REL = 1e-9        # areas within this fraction of each other are equal (of the larger
                             # area, of 1 mm^2 at least, or of the mesh's surface)
ON_BED_HEIGHT_REL = 1e-3     # a facet within this fraction of the part's height of its lowest
                             # level lies on the bed
ZERO_NORM = 1e-12            # a unit vector's component, or the norm of a direction or of a
                             # cross product of unit vectors, below this is rounding noise: zero
TEMPLATE_EQUAL = 1e-8        # PrusaSlicer's macro language: numbers this near compare equal
ZERO_RATIO = 1e-12           # filament per mm of move below this caps no feed rate
STRAIGHT_ON = 1e-12          # a junction whose half-angle sine is within this of 1 goes straight
                             # on (no junction speed limit)
ZERO_COST = 1e-12            # a layer's mean work estimate below this is none
FLAT_FACE_DEG = 1e-3         # the flat-face tolerance is never below this angle
FACE_SNAP_RAD = 1e-3         # a flat face within this angle of the polished direction is tried
                             # exactly on the bed
POLISH_END_STEP_RAD = 1e-5   # the optimizer's polish stops when its step is below this angle
FINALIST_END_STEP_RAD = 1e-3 # ... and its coarse polish of each finalist, below this one
