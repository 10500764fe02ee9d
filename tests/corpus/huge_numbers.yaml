# Huge numbers where a float is expected, and 1e308 / 2^31 - 1 for stage parameters (issue 16).
# Stage parameters are refused at load: the run names a missing capture, so an accepted value
# shows as a "capture directory not found" message instead of the parameter's.
family: huge-numbers
cases:
  - id: orientation-400-digits
    setup: [{replace: cap/capture.yaml, old: "  - 1.0\n", new: "  - @HUGE@\n"}]
    argv: [validate, "@CAP@/capture.yaml"]
    exit: 2
    message: orientation
  - id: time-400-digits
    setup: [{replace: cap/capture.yaml, old: "time: 0.5", new: "time: @HUGE@"}]
    argv: [validate, "@CAP@/capture.yaml"]
    exit: 2
    message: time
  - id: time-400-digits-run
    setup: [{replace: cap/capture.yaml, old: "time: 0.5", new: "time: @HUGE@"}]
    argv: [run, "@PIPES@/tiny.yaml", --capture, "@CAP@", --out, "@OUT@", --no-cache]
    out: "@OUT@"
    exit: 2
    message: time
  - id: material-corners-400-digits
    setup:
      - {truth: true}
      - {replace: cap/ground_truth/truth.yaml, old: "- - 20.0", new: "- - @HUGE@"}
    argv: [validate, "@CAP@/ground_truth/truth.yaml"]
    exit: 2
    message: material_corners
  - id: material-corners-400-digits-run
    setup:
      - {truth: true}
      - {replace: cap/ground_truth/truth.yaml, old: "- - 20.0", new: "- - @HUGE@"}
    argv: [run, "@PIPES@/tiny.yaml", --capture, "@CAP@", --out, "@OUT@", --no-cache]
    out: "@OUT@"
    exit: 2
    message: material_corners
  - id: with-fraction-400-digits
    setup: [{write_from: pipelines/tiny.yaml, to: work/p.yaml, old: "{working_size: 32}",
             new: "{working_size: 32, fraction: @HUGE@}"}]
    argv: [validate, "@WORK@/p.yaml"]
    exit: 2
    message: fraction
  - id: set-align-ratio-400-digits
    argv: [run, "@PIPES@/tiny.yaml", --capture, "@ROOT@/missing", --set, "align.ratio=@HUGE@"]
    exit: 2
    message: align.ratio
  - id: cx-1e308
    setup: [{replace: cap/capture.yaml, old: "cx: 47.5", new: "cx: 1.0e+308"}]
    argv: [validate, "@CAP@/capture.yaml"]
    exit: 2
    message: cx
  - id: cx-1e308-plain
    setup: [{replace: cap/capture.yaml, old: "cx: 47.5", new: "cx: 1e308"}]
    argv: [validate, "@CAP@/capture.yaml"]
    exit: 2
    message: cx
  - id: cx-1e308-run
    setup: [{replace: cap/capture.yaml, old: "cx: 47.5", new: "cx: 1.0e+308"}]
    argv: [run, "@PIPES@/tiny.yaml", --capture, "@CAP@", --out, "@OUT@", --no-cache]
    out: "@OUT@"
    exit: 2
    message: cx
  - id: set-align.max_scale-1e308
    argv: [run, "@PIPES@/best.yaml", --capture, "@ROOT@/missing", --set, "align.max_scale=1.0e+308"]
    exit: 2
    message: align.max_scale
  - id: set-align.max_scale-1e308-plain
    argv: [run, "@PIPES@/best.yaml", --capture, "@ROOT@/missing", --set, "align.max_scale=1e308"]
    exit: 2
    message: align.max_scale
  - id: with-align.max_scale-1e308
    setup: [{set_param: work/p.yaml, from: pipelines/best.yaml, stage: align, param: max_scale,
             value: "1.0e+308"}]
    argv: [validate, "@WORK@/p.yaml"]
    exit: 2
    message: max_scale
  - id: set-segment.noise_floor-1e308
    argv: [run, "@PIPES@/best.yaml", --capture, "@ROOT@/missing", --set, "segment.noise_floor=1.0e+308"]
    exit: 2
    message: segment.noise_floor
  - id: set-segment.noise_floor-1e308-plain
    argv: [run, "@PIPES@/best.yaml", --capture, "@ROOT@/missing", --set, "segment.noise_floor=1e308"]
    exit: 2
    message: segment.noise_floor
  - id: with-segment.noise_floor-1e308
    setup: [{set_param: work/p.yaml, from: pipelines/best.yaml, stage: segment, param: noise_floor,
             value: "1.0e+308"}]
    argv: [validate, "@WORK@/p.yaml"]
    exit: 2
    message: noise_floor
  - id: set-refine.max_scale-1e308
    argv: [run, "@PIPES@/best.yaml", --capture, "@ROOT@/missing", --set, "refine.max_scale=1.0e+308"]
    exit: 2
    message: refine.max_scale
  - id: set-refine.max_scale-1e308-plain
    argv: [run, "@PIPES@/best.yaml", --capture, "@ROOT@/missing", --set, "refine.max_scale=1e308"]
    exit: 2
    message: refine.max_scale
  - id: with-refine.max_scale-1e308
    setup: [{set_param: work/p.yaml, from: pipelines/best.yaml, stage: refine, param: max_scale,
             value: "1.0e+308"}]
    argv: [validate, "@WORK@/p.yaml"]
    exit: 2
    message: max_scale
  - id: set-composite.noise_scale-1e308
    argv: [run, "@PIPES@/best.yaml", --capture, "@ROOT@/missing", --set, "composite.noise_scale=1.0e+308"]
    exit: 2
    message: composite.noise_scale
  - id: set-composite.noise_scale-1e308-plain
    argv: [run, "@PIPES@/best.yaml", --capture, "@ROOT@/missing", --set, "composite.noise_scale=1e308"]
    exit: 2
    message: composite.noise_scale
  - id: with-composite.noise_scale-1e308
    setup: [{set_param: work/p.yaml, from: pipelines/best.yaml, stage: composite, param: noise_scale,
             value: "1.0e+308"}]
    argv: [validate, "@WORK@/p.yaml"]
    exit: 2
    message: noise_scale
  - id: set-composite.glare_sigma_px-1e308
    argv: [run, "@PIPES@/best.yaml", --capture, "@ROOT@/missing", --set, "composite.glare_sigma_px=1.0e+308"]
    exit: 2
    message: composite.glare_sigma_px
  - id: set-composite.glare_sigma_px-1e308-plain
    argv: [run, "@PIPES@/best.yaml", --capture, "@ROOT@/missing", --set, "composite.glare_sigma_px=1e308"]
    exit: 2
    message: composite.glare_sigma_px
  - id: with-composite.glare_sigma_px-1e308
    setup: [{set_param: work/p.yaml, from: pipelines/best.yaml, stage: composite, param: glare_sigma_px,
             value: "1.0e+308"}]
    argv: [validate, "@WORK@/p.yaml"]
    exit: 2
    message: glare_sigma_px
  - id: set-composite.glare_fine_sigma_px-1e308
    argv: [run, "@PIPES@/best.yaml", --capture, "@ROOT@/missing", --set, "composite.glare_fine_sigma_px=1.0e+308"]
    exit: 2
    message: composite.glare_fine_sigma_px
  - id: set-composite.glare_fine_sigma_px-1e308-plain
    argv: [run, "@PIPES@/best.yaml", --capture, "@ROOT@/missing", --set, "composite.glare_fine_sigma_px=1e308"]
    exit: 2
    message: composite.glare_fine_sigma_px
  - id: with-composite.glare_fine_sigma_px-1e308
    setup: [{set_param: work/p.yaml, from: pipelines/best.yaml, stage: composite, param: glare_fine_sigma_px,
             value: "1.0e+308"}]
    argv: [validate, "@WORK@/p.yaml"]
    exit: 2
    message: glare_fine_sigma_px
  - id: set-composite.low_sigma_px-1e308
    argv: [run, "@PIPES@/best.yaml", --capture, "@ROOT@/missing", --set, "composite.low_sigma_px=1.0e+308"]
    exit: 2
    message: composite.low_sigma_px
  - id: set-composite.low_sigma_px-1e308-plain
    argv: [run, "@PIPES@/best.yaml", --capture, "@ROOT@/missing", --set, "composite.low_sigma_px=1e308"]
    exit: 2
    message: composite.low_sigma_px
  - id: with-composite.low_sigma_px-1e308
    setup: [{set_param: work/p.yaml, from: pipelines/best.yaml, stage: composite, param: low_sigma_px,
             value: "1.0e+308"}]
    argv: [validate, "@WORK@/p.yaml"]
    exit: 2
    message: low_sigma_px
  - id: set-composite.lean_sigma_px-1e308
    argv: [run, "@PIPES@/best.yaml", --capture, "@ROOT@/missing", --set, "composite.lean_sigma_px=1.0e+308"]
    exit: 2
    message: composite.lean_sigma_px
  - id: set-composite.lean_sigma_px-1e308-plain
    argv: [run, "@PIPES@/best.yaml", --capture, "@ROOT@/missing", --set, "composite.lean_sigma_px=1e308"]
    exit: 2
    message: composite.lean_sigma_px
  - id: with-composite.lean_sigma_px-1e308
    setup: [{set_param: work/p.yaml, from: pipelines/best.yaml, stage: composite, param: lean_sigma_px,
             value: "1.0e+308"}]
    argv: [validate, "@WORK@/p.yaml"]
    exit: 2
    message: lean_sigma_px
  - id: set-composite.memory_mb-1e308
    argv: [run, "@PIPES@/best.yaml", --capture, "@ROOT@/missing", --set, "composite.memory_mb=1.0e+308"]
    exit: 2
    message: composite.memory_mb
  - id: set-composite.memory_mb-1e308-plain
    argv: [run, "@PIPES@/best.yaml", --capture, "@ROOT@/missing", --set, "composite.memory_mb=1e308"]
    exit: 2
    message: composite.memory_mb
  - id: with-composite.memory_mb-1e308
    setup: [{set_param: work/p.yaml, from: pipelines/best.yaml, stage: composite, param: memory_mb,
             value: "1.0e+308"}]
    argv: [validate, "@WORK@/p.yaml"]
    exit: 2
    message: memory_mb
  - id: set-fit.refine_search_px-1e308
    argv: [run, "@PIPES@/best.yaml", --capture, "@ROOT@/missing", --set, "fit.refine_search_px=1.0e+308"]
    exit: 2
    message: fit.refine_search_px
  - id: set-fit.refine_search_px-1e308-plain
    argv: [run, "@PIPES@/best.yaml", --capture, "@ROOT@/missing", --set, "fit.refine_search_px=1e308"]
    exit: 2
    message: fit.refine_search_px
  - id: with-fit.refine_search_px-1e308
    setup: [{set_param: work/p.yaml, from: pipelines/best.yaml, stage: fit, param: refine_search_px,
             value: "1.0e+308"}]
    argv: [validate, "@WORK@/p.yaml"]
    exit: 2
    message: refine_search_px
  - id: set-fit.refine_search_px-100000
    argv: [run, "@PIPES@/best.yaml", --capture, "@ROOT@/missing", --set, "fit.refine_search_px=100000"]
    exit: 2
    message: fit.refine_search_px
  - id: set-segment.open_radius-2147483647
    argv: [run, "@PIPES@/best.yaml", --capture, "@ROOT@/missing", --set, "segment.open_radius=2147483647"]
    exit: 2
    message: segment.open_radius
  - id: set-segment.close_radius-2147483647
    argv: [run, "@PIPES@/best.yaml", --capture, "@ROOT@/missing", --set, "segment.close_radius=2147483647"]
    exit: 2
    message: segment.close_radius
  - id: run-sim-reproject.width-32768
    # executed on the simulated studio capture: refused (at load or before the texture is
    # allocated), in bounded memory
    capture: sim
    subprocess: true
    argv: [run, "@PIPES@/numpy.yaml", --capture, "@SIM@", --out, "@OUT@", --no-debug,
           --set, "reproject.width=32768"]
    out: "@OUT@"
    exit: 2
    message: width
  - id: run-sim-reproject.width-1-height-32768
    # executed on the simulated studio capture: refused (at load or before the texture is
    # allocated), in bounded memory
    capture: sim
    subprocess: true
    argv: [run, "@PIPES@/numpy.yaml", --capture, "@SIM@", --out, "@OUT@", --no-debug,
           --set, "reproject.width=1", "--set", "reproject.height=32768"]
    out: "@OUT@"
    exit: 2
    message: height
