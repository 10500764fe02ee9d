# Values that made a run take days (issue 16): each must be refused at load, exit 2, within
# 10 s. Run in a fresh process with a 30 s timeout, on the tiny capture (which an accepted value
# would start to compute on).
family: hangs
cases:
  - id: segment-open-radius-5000
    subprocess: true
    argv: [run, "@PIPES@/best.yaml", --capture, "@CAP@", --out, "@OUT@", --no-cache, --no-debug,
           --set, segment.open_radius=5000]
    out: "@OUT@"
    exit: 2
    message: open_radius
  - id: refine-hp-sigma-1e308
    subprocess: true
    argv: [run, "@PIPES@/best.yaml", --capture, "@CAP@", --out, "@OUT@", --no-cache, --no-debug,
           --set, refine.hp_sigma=1.0e+308]
    out: "@OUT@"
    exit: 2
    message: hp_sigma
  - id: composite-window-iterations-int-max
    subprocess: true
    argv: [run, "@PIPES@/best.yaml", --capture, "@CAP@", --out, "@OUT@", --no-cache, --no-debug,
           --set, composite.method=window, --set, composite.iterations=2147483647]
    out: "@OUT@"
    exit: 2
    message: iterations
  - id: fit-restarts-1000-iterations-1000000
    subprocess: true
    argv: [run, "@PIPES@/best.yaml", --capture, "@CAP@", --out, "@OUT@", --no-cache, --no-debug,
           --set, fit.restarts=1000, --set, fit.iterations=1000000]
    out: "@OUT@"
    exit: 2
    message: fit.
