# Environment variables, the seed and truth.yaml alone (issue 16).
family: environment
cases:
  - id: frame-cache-inf-validate
    env: {DIFFTEX_FRAME_CACHE_MB: inf}
    argv: [validate, "@CAP@/capture.yaml"]
    exit: 2
    message: DIFFTEX_FRAME_CACHE_MB
  - id: frame-cache-inf-run
    env: {DIFFTEX_FRAME_CACHE_MB: inf}
    argv: [run, "@PIPES@/tiny.yaml", --capture, "@CAP@", --out, "@OUT@", --no-cache]
    out: "@OUT@"
    exit: 2
    message: DIFFTEX_FRAME_CACHE_MB
  - id: frame-cache-nan
    env: {DIFFTEX_FRAME_CACHE_MB: nan}
    argv: [validate, "@CAP@/capture.yaml"]
    exit: 2
    message: DIFFTEX_FRAME_CACHE_MB
  - id: frame-cache-400-digits
    env: {DIFFTEX_FRAME_CACHE_MB: "@HUGE@"}
    argv: [validate, "@CAP@/capture.yaml"]
    exit: 2
    message: DIFFTEX_FRAME_CACHE_MB
  - id: pixel-budget-text
    env: {DIFFTEX_PIXEL_BUDGET: lots}
    argv: [validate, "@CAP@/capture.yaml"]
    exit: 2
    message: DIFFTEX_PIXEL_BUDGET
  - id: set-seed-2-64
    argv: [run, "@PIPES@/tiny.yaml", --capture, "@ROOT@/missing", --set, seed=18446744073709551616]
    exit: 2
    message: seed
  - id: yaml-seed-2-64
    setup: [{write_from: pipelines/tiny.yaml, to: work/p.yaml, old: "seed: 0",
             new: "seed: 18446744073709551616"}]
    argv: [validate, "@WORK@/p.yaml"]
    exit: 2
    message: seed
  - id: set-seed-max-accepted
    # 2^63 - 1 is accepted: the run then stops at the missing capture
    argv: [run, "@PIPES@/tiny.yaml", --capture, "@ROOT@/missing", --set, seed=9223372036854775807]
    exit: 2
    message: "@ROOT@/missing"
  - id: truth-frames-5
    setup: [{write: cap/ground_truth/truth.yaml, text: "difftex_truth: 1\nframes: 5\n"}]
    argv: [validate, "@CAP@/ground_truth/truth.yaml"]
    exit: 2
    message: frames
  - id: truth-valid-alone
    setup: [{truth: true}]
    argv: [validate, "@CAP@/ground_truth/truth.yaml"]
    exit: 0
