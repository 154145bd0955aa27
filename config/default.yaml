# slicerd default profile: a generic 220 x 220 x 250 mm Marlin printer, 0.4 mm nozzle,
# 1.75 mm PLA. These values equal the built-in defaults that slicerd uses without
# --config (a test keeps them in step; `slicerd config` prints the effective profile).
# Copy it and change what differs for your printer. Every key is checked: an unknown
# key or an out-of-range value is refused with a one-line error.

printer:
  name: "Generic Marlin 220x220x250"   # shown in G-code headers
  bed_x_mm: 220.0   # printable bed width (X)
  bed_y_mm: 220.0   # printable bed depth (Y)
  bed_origin_x_mm: 0.0   # the machine's X at the printable bed's corner: every X the G-code holds is the bed's plus this (PrusaSlicer's bed_shape starting off 0,0)
  bed_origin_y_mm: 0.0   # the same for Y
  max_z_mm: 250.0   # printable height (Z)
  nozzle_diameter_mm: 0.4   # the nozzle's bore; extrusion widths are factors of it
  filament_diameter_mm: 1.75   # the filament's diameter; E is in mm of it
  filament_density_g_cm3: 1.24   # PLA 1.24
  extrusion_multiplier: 1.0   # every extrusion's E is multiplied by this (the filament's flow calibration; PrusaSlicer's extrusion_multiplier)
  min_layer_height_mm: 0.08   # thinnest layer (the optimizer's lower bound on h)
  max_layer_height_mm: 0.32   # thickest layer (the optimizer's upper bound on h)
  first_layer_height_mm: 0.2   # the first layer's thickness, whatever h the optimizer chooses
  z_step_mm: 0.04   # layer heights are snapped to multiples of it; 0 disables
  max_nozzle_temp_c: 275.0   # the hottest nozzle target the printer takes (gcode: temperatures and every temperature command of a dropped or uploaded G-code are held to it)
  max_bed_temp_c: 120.0   # the hottest bed target, held to like max_nozzle_temp_c

mesh:
  max_facets: 5000000   # models with more facets are refused
  max_file_size_mb: 512.0   # larger model files are refused
  merge_tolerance_mm: 1.0e-05   # vertices closer than this are one vertex

objective:
  form: "printable"   # paper: Y = k1 dV + k2 T (eq. 1); printable: Y in seconds of print time with quality, support and bed contact
  k1: 0.6   # paper form: weight of the volume error (mm^3)
  k2: 0.4   # paper form: weight of the layer count
  flat_tolerance_deg: 0.5   # facets this close to a layer plane make no step (eq. 9)
  quality_s_mm3: 15.0   # printable: print seconds worth 1 mm^3 less surface error (staircase dV and the extrusions' rounded edges); higher = thinner layers
  overhang_angle_deg: 50.0   # printable: facets overhanging more than this from vertical need support
  support_s_mm3: 0.3   # printable: seconds charged per mm^3 of estimated support region beyond its print time (material, removal, scars)
  bed_contact_s_mm2: 20.0   # printable: seconds credited per mm^2 of flat face on the bed, up to bed_contact_target_mm2
  bed_contact_target_mm2: 100.0   # printable: bed contact beyond this earns nothing more; less is warned
  keep_as_given_s: 10.0   # printable: the model as given (+Z up) is kept where its Y is within this many seconds of the optimum's (a tie: the XYZ cube prints as drawn); 0 = always the optimum
  layer_time_s: 1.55   # printable time: seconds per layer (layer change, travel, retraction)
  surface_time_s_mm: 0.052   # printable time: seconds per mm^2 of surface per mm of layer height (walls: perimeters / wall speed)
  volume_time_s_mm2: 0.0104   # printable time: seconds per mm^3 of part per mm of layer height (infill and skins)
  support_time_s_mm2: 0.0074   # printable time: seconds per mm^3 of support region per mm of layer height (support at ~20 % density)

optimizer:
  iterations: 200   # GSO iterations
  population: 20   # GSO members
  seed: 1   # random seed; a seed gives one result
  initial_head_angle_rad: 0.7853981633974483   # initial head angle of every member
  head_constant_a: 0   # a of eqs. 15/18; 0 means round(sqrt(dimensions + 1))
  scrounger_fraction: 0.8   # share of the non-producers that scrounge (eq. 16)
  seed_facet_normals: true   # start members on the dominant facet normals
  polish: true   # refine the best point locally on the exact objective
  fit_build_volume: true   # directions whose part does not fit are infeasible
  normal_bins: 12   # cube-map bins per axis for the fast objective inside the search; 0 = exact

slicer:
  adaptive: false   # adaptive layer plan (the paper's AAD) instead of uniform
  cap_holes: true   # cap the holes of an open mesh before slicing, so every section is closed (the optimizer sees the mesh as loaded)
  adaptive_area_deviation: 0.05   # AAD: a layer may be as thick as keeps area(bottom xor top section) within this fraction of the bottom section's area (paper: 5 %)
  adaptive_area_threshold_mm2: 0.28   # AAD: ... or within this absolute area (paper: 0.28 mm^2)
  min_loop_area_mm2: 0.01   # smaller loops are dropped
  precision_grid_mm: 1.0e-06   # every layer's region is made valid and its coordinates snapped to a grid of this size, once, at the slicer's output; later geometry (walls, infill, supports) works on that grid, which keeps it robust on self-intersecting meshes
  gap_close_mm: 0.5   # open chains with a smaller gap are closed
  gap_close_ratio: 0.05   # open chains whose gap is at most this fraction of their length are closed too (a scanned shell with a hole in its side); 0 = only slicer.gap_close_mm
  measure_samples: 2   # cross-sections per layer for the measured volume error (rounded up to even: as many below the cut as above, at the Gauss-Radau heights)

support:
  enabled: "auto"   # auto: support where an overhang needs it, gaps shorter than max_bridge_mm bridged; on: support under every overhang, bridges too; off: none
  buildplate_only: false   # support only where it stands on the bed, never on the part
  angle_deg: 50.0   # overhang angle from vertical beyond which support is needed (Cura's 50)
  xy_distance_mm: 0.7   # horizontal gap between support and the part
  z_distance_mm: 0.2   # vertical gap between the support's top and the part above; rounded up to whole layers
  spacing_mm: 2.5   # line spacing of the sparse body
  interface_layers: 3   # dense layers at the top of the support, under the part
  interface_spacing_mm: 0.7   # line spacing of the interface layers
  expand_mm: 0.3   # overhangs are grown by this (at least h * tan(angle_deg) + 0.05) inside their layer, so the crescents of a gentle slope merge into one area; 0 = not at all
  closing_radius_mm: 2.0   # support areas closer than twice this are merged into one (a morphological closing, PrusaSlicer's support_material_closing_radius, round): one island and one sheath instead of many small ones, the body's lines only where support is needed; 0 = not at all
  min_area_mm2: 1.0   # support islands smaller than this (after merging) are dropped
  speed_mm_s: 50.0   # sparse support body
  interface_speed_mm_s: 40.0   # dense interface layers under the part
  flow_percent: 100.0   # support and interface flow, % of a normal line's
  bridges: true   # print skin over air anchored on both sides as straight bridge lines across the shortest span
  max_bridge_mm: 8.0   # a gap narrower than this, anchored on both sides, is bridged and (enabled: auto) needs no support
  bridge_speed_mm_s: 25.0   # bridge lines over air
  bridge_flow_percent: 100.0   # bridge flow, % of a normal line's
  much_support_percent: 30.0   # warn when the support volume exceeds this % of the part's volume

toolpaths:
  perimeters: 2   # walls (loops) around every island
  extrusion_width_factor: 1.125   # extrusion width = factor x nozzle
  first_layer_width_factor: 1.125   # first-layer extrusion width = factor x nozzle
  wall_order: "inner_first"   # print the outer wall last (inner_first) or first
  seam_position: "aligned"   # where wall loops start (PrusaSlicer's seam_position): aligned: at the seam of the layer below, so seams stack into one line (fresh ones in a concave corner); rear: at the back (largest Y); nearest: at the vertex nearest the nozzle; random: anywhere along the loop
  thin_walls: true   # regions too thin for a wall get a single centre line
  infill_percent: 20.0   # sparse infill density; 100 fills solid
  infill_pattern: "grid"   # sparse infill pattern: rectilinear (one direction a layer, alternating), grid (both every layer) or gyroid (the gyroid surface's section, its period set by the density; its lines are not joined)
  skin_pattern: "rectilinear"   # solid fill (top and bottom skins, small and 100 % solid islands): rectilinear (zigzags in the shortest tour) or monotonic (PrusaSlicer's: of two neighbouring lines the lower across them is always printed first, so no line is laid against the far side of a later one)
  infill_angle_deg: 45.0   # sparse and solid infill run at +/- this angle
  infill_overlap_percent: 25.0   # sparse infill lines run on this % of a width into the walls (measured along the line)
  connect_infill: true   # join neighbouring sparse infill lines with a short extrusion inside the part (at most two line spacings) instead of a travel
  skin_overlap_percent: 0.0   # solid infill lines run on this % of a width into the walls (along the line); 0 keeps 100 % infill volume-exact
  solid_infill_below_area_mm2: 70.0   # an island whose infill area is smaller than this is filled solid
  top_layers: 4   # solid layers under a top surface (at least min_skin_thickness_mm)
  bottom_layers: 3   # solid layers over a bottom surface (at least min_skin_thickness_mm)
  min_skin_thickness_mm: 0.7   # top/bottom skins are at least this thick, whatever the layer heights
  print_speed_mm_s: 60.0   # infill (and solid infill, unless skin_speed_mm_s)
  skin_speed_mm_s: 0.0   # solid infill (top and bottom skins); 0 = print_speed_mm_s; PrusaSlicer's solid_infill_speed
  wall_speed_mm_s: 45.0   # inner walls
  outer_wall_speed_mm_s: 35.0   # outer walls (the visible surface)
  travel_speed_mm_s: 150.0   # moves without extrusion
  first_layer_speed_mm_s: 25.0   # every extrusion of layer 0
  retract_length_mm: 0.8   # filament pulled back before a retracted travel
  retract_speed_mm_s: 35.0   # speed of the retraction and of the un-retraction
  retract_min_travel_mm: 1.5   # travels longer than this retract; shorter ones only when they leave the part (cross a perimeter); with combing only travels that leave the part retract
  combing: true   # a travel that stays inside the layer's part does not retract, however long (Cura's combing, PrusaSlicer's only_retract_when_crossing_perimeters); false: travels longer than retract_min_travel_mm retract too
  retract_layer_change: false   # the travel to each layer's first path retracts, whatever its length (PrusaSlicer's retract_layer_change); false: as any other travel
  z_hop_mm: 0.0   # lift on every retracted travel; 0 = off
  adhesion: "auto"   # auto: a brim when the first-layer contact is small for the part's height (auto_brim_height_ratio), else a skirt
  auto_brim_height_ratio: 2.5   # adhesion auto: a brim when the part is taller than this many times the diameter of a disc with its first-layer contact area
  skirt_loops: 1   # adhesion skirt: loops around the first layer
  skirt_distance_mm: 6.0   # adhesion skirt: gap between the skirt and the part
  brim_width_mm: 5.0   # adhesion brim: width of the loops attached to the part's first layer
  resolution_mm: 0.02   # paths are simplified to it; no segment is shorter
  repair_grid_mm: 0.001   # a layer whose geometry GEOS fails on is made valid, snapped to a grid of this size (10x, 100x if need be) and done again; each repair is a warning naming the layer
  workers: 0   # processes for the per-layer work of the support, toolpath and writer stages and the measured volume error; 0 = auto: the CPUs slicerd may run on (at most 8); 1 = all in one process. The G-code is the same whatever the number

gcode:
  nozzle_temp_c: 210.0   # nozzle temperature from the second layer on
  first_layer_nozzle_temp_c: 215.0   # nozzle temperature for the first layer
  bed_temp_c: 60.0   # bed temperature from the second layer on
  first_layer_bed_temp_c: 60.0   # bed temperature for the first layer
  relative_e: false   # M83 instead of M82
  min_layer_time_s: 10.0   # a layer that would print faster is slowed down to last this long: its extrusions, the fastest first, not below min_print_speed_mm_s (bridges keep their speed); PrusaSlicer's slowdown_below_layer_time; 0 = off
  min_print_speed_mm_s: 15.0   # min_layer_time_s slows no extrusion below this speed
  fan_below_layer_time_s: 60.0   # a layer shorter than this runs the fan between min_fan_percent (at this time) and max_fan_percent (at min_layer_time_s and below)
  min_fan_percent: 100.0   # part fan on layers of fan_below_layer_time_s and longer (with fan_always_on)
  max_fan_percent: 100.0   # part fan on layers of min_layer_time_s and shorter
  fan_always_on: true   # long layers run the fan at min_fan_percent; false: off on them
  fan_start_layer: 1   # the fan is off below this layer index (0 = first), bridges too; PrusaSlicer's disable_fan_first_layers
  full_fan_layer: 0   # the fan ramps up linearly from fan_start_layer to this layer index (PrusaSlicer's full_fan_speed_layer); 0 = no ramp
  fan_pwm_exact: false   # M106 S as the percentage times 2.55 with its decimals (S84.15 for 33 %), as PrusaSlicer writes it; false: rounded to a whole number (S84)
  bridge_fan_percent: 100.0   # part fan while printing bridges, where it is more than the layer's
  start_gcode: "M140 S{first_layer_bed_temp_c} ; bed heating, no wait\nM104 S{first_layer_nozzle_temp_c} ; nozzle heating, no wait\nG28 ; home all axes\nM190 S{first_layer_bed_temp_c} ; wait for the bed\nM109 S{first_layer_nozzle_temp_c} ; wait for the nozzle\nG90 ; absolute XYZ\nG1 Z5 F{travel_speed_mm_min} ; lift off the bed"   # template run before the first layer
  end_gcode: "M104 S0 ; nozzle off\nM140 S0 ; bed off\nM107 ; fan off\nG91\nG1 Z10 F600 ; lift the nozzle off the part\nG90\nG1 X0 Y{bed_y_mm} F{travel_speed_mm_min} ; present the part\nM84 ; motors off"   # template run after the last layer
  before_layer_gcode: ""   # template run before each layer's ;LAYER_CHANGE (template_language prusaslicer)
  layer_gcode: ""   # template run after each layer's change (template_language prusaslicer)
  template_language: "slicerd"   # slicerd: {name} variables (template_variables); prusaslicer: PrusaSlicer's macro language ([key], {expression}, {if}...{endif}; docs/profiles.md) on template_values and the print's values (layer_z, max_layer_z, ...)
  template_values: []   # template_language prusaslicer: the PrusaSlicer options the templates read, 'key = value' as in its INI (slicerd profile import writes them)
  max_acceleration_mm_s2: 1000.0   # printing moves (M204 P)
  travel_acceleration_mm_s2: 1500.0   # travel moves (M204 T)
  retract_acceleration_mm_s2: 1000.0   # E-only moves (M204 R)
  default_acceleration_mm_s2: 0.0   # per-feature accelerations on (PrusaSlicer's default_acceleration), each capped at max_acceleration_mm_s2; 0 = off
  first_layer_acceleration_mm_s2: 0.0   # with default_acceleration_mm_s2: every path of the first layer; 0 = by feature
  perimeter_acceleration_mm_s2: 0.0   # with default_acceleration_mm_s2: walls; 0 = the default
  bridge_acceleration_mm_s2: 0.0   # with default_acceleration_mm_s2: bridges; 0 = the default
  infill_acceleration_mm_s2: 0.0   # with default_acceleration_mm_s2: infill and skin; 0 = the default
  acceleration_word: "P"   # the per-feature M204's letter: P (printing only; Marlin 2, RepRapFirmware) or S (printing and travel; Marlin 1)
  max_feedrate_xy_mm_s: 300.0   # per axis (M203 X Y)
  max_feedrate_z_mm_s: 12.0   # M203 Z
  max_feedrate_e_mm_s: 120.0   # M203 E
  junction_deviation_mm: 0.013   # Marlin junction deviation (M205 J)
  write_machine_limits: true   # emit M201/M203/M204/M205 from these values
  progress: true   # M73 progress and remaining time at each layer
  thumbnails: ["48x48", "300x300"]   # pictures of the part as placed on the bed, written near the top of the G-code as PrusaSlicer's PNG thumbnails (read by OctoPrint, Moonraker, PrusaLink), WIDTHxHEIGHT pixels each (1 to 1024), in this order; [] writes none

serial:
  port: "virtual"   # 'virtual' (built-in virtual printer) or a device path
  baud: 115200   # 0 leaves the port's speed alone (ptys)
  mode: "window"   # window: lines in flight up to the printer's RX buffer; ping-pong: one line per ok
  connect_timeout_s: 10.0   # how long the printer may take to answer after the port opens
  response_timeout_s: 10.0   # silence before an M105 probe
  safe_stop_gcode: "M104 S0\nM140 S0\nM107\nM84"   # heaters, fan and motors off: sent on every way out of a print but done (cancel, failure, halt, a bug), after a job that left its heaters on, and at start to a printer whose print a kill cut off; no move or homing (refused)
  rx_buffer_size: 128   # the printer's RX_BUFFER_SIZE: bytes in flight in window mode
  blocking_timeout_s: 1800.0   # silence allowed while M109/M190/G28/G29/G4/M400 runs
  max_resend_repeats: 10   # the same line requested this often in a row ends the job
  autoreport_interval_s: 2   # M155 temperature autoreport when offered; 0 = off
  progress_interval_s: 0.25   # progress callback period
  sync_probe_lines: 50   # window mode without ADVANCED_OK: an M105 probe every N lines re-synchronises the count of oks after one was lost; 0 = off
  line_mode: false   # while a job streams, the port in canonical mode: a wait ends only once a whole line has come (for an adapter that hands a line over in pieces)

daemon:
  inbox: "inbox"   # watched folder; one subfolder per printer, files at the top are served by the first idle printer
  done_dir: "done"   # outcomes that printed (or sliced, with no printer)
  failed_dir: "failed"   # refused, failed, cancelled and interrupted jobs
  work_dir: "work"   # claimed files, the job store and the control socket; must be on the inbox's file system (claims are renames)
  db_path: ""   # job store (SQLite, WAL); empty = WORK_DIR/slicerd.db
  store: ""   # the job store: empty or 'sqlite' = the SQLite file db_path; postgresql://USER@HOST/DB = a farm's shared queue (docs/farm.md)
  host_name: ""   # this host's name in a farm (daemon.store: postgresql://); empty = the machine's host name
  heartbeat_s: 2.0   # a farm host beats (and updates its printers) this often
  host_timeout_s: 15.0   # a farm host silent this long is down: its prints interrupted, its other jobs back in the queue
  socket_path: ""   # control socket (mode 0600); empty = WORK_DIR/control.sock
  stable_time_s: 2.0   # size and mtime unchanged this long before a file is taken
  watch: "auto"   # auto: watchdog's native observer, polling if it cannot start
  poll_interval_s: 1.0   # rescan period (the polling fallback, and the safety net)
  max_file_size_mb: 512.0   # larger inbox files are refused before they are read
  job_timeout_s: 900.0   # wall time for one model's slicing
  job_memory_mb: 4096.0   # memory (address space) a slicing job may add to its child's start-up size
  reprocess_duplicates: false   # process a file whose content equals an earlier done or active job's
  on_sigterm: "stop"   # stop: cancel the print (safe-stop, job interrupted); finish: let the current print end, then exit
  on_event: ""   # shell command run (detached) on each job event, the job in SLICERD_* environment variables; empty = none
  on_event_timeout_s: 30.0   # an on_event command running longer is killed
  progress_percent: 25.0   # a progress event every this many percent of a print; 0 = none
  apprise_urls: []   # apprise notification URLs (pip install 'slicerd[notify]'), same events
  http_listen: "127.0.0.1:5000"   # HOST:PORT of the web dashboard and the OctoPrint-compatible upload API; empty = off; a port in use leaves the daemon running without it
  http_allow_remote: false   # let http_listen be an address other hosts reach (not loopback); every change still needs the API key
  http_read_without_key: true   # requests that only read (the dashboard, status, the event stream) from loopback need no X-Api-Key; anything that changes something always does
  http_max_upload_mb: 256.0   # larger uploads are refused (413) while they arrive
  http_zeroconf: true   # announce the dashboard and API as _octoprint._tcp by mDNS (pip install 'slicerd[zeroconf]') when http_listen is not loopback
  manual_gcode_allow: ["G0", "G1", "G28", "G90", "G91", "G92", "M18", "M82", "M83", "M84", "M104", "M105", "M106", "M107", "M109", "M114", "M117", "M140", "M190", "M220", "M221"]   # the G-code commands a client may send an idle printer (OctoPrint's printer/command, tool, bed, printhead)
  manual_heat_timeout_s: 1800.0   # heaters a client's command switched on stay on this long without a job, then the safe stop
