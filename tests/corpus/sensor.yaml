# metadata.sensor values the compositor used unchecked (issue 16): refused at open, naming
# the key, through `difftex validate` and `difftex run` alike.
family: sensor
cases:
  - id: read-noise-negative-validate
    setup: [{append: cap/capture.yaml, text: "metadata:\n  source: test\n  sensor: {read_noise: -1.0, shot_noise: 0.001}\n"}]
    argv: [validate, "@CAP@/capture.yaml"]
    exit: 2
    message: read_noise
  - id: read-noise-negative-run
    setup: [{append: cap/capture.yaml, text: "metadata:\n  source: test\n  sensor: {read_noise: -1.0, shot_noise: 0.001}\n"}]
    argv: [run, "@PIPES@/tiny.yaml", --capture, "@CAP@", --out, "@OUT@", --no-cache]
    out: "@OUT@"
    exit: 2
    message: read_noise
  - id: read-noise-bool-validate
    setup: [{append: cap/capture.yaml, text: "metadata:\n  source: test\n  sensor: {read_noise: true, shot_noise: 0.001}\n"}]
    argv: [validate, "@CAP@/capture.yaml"]
    exit: 2
    message: read_noise
  - id: read-noise-bool-run
    setup: [{append: cap/capture.yaml, text: "metadata:\n  source: test\n  sensor: {read_noise: true, shot_noise: 0.001}\n"}]
    argv: [run, "@PIPES@/tiny.yaml", --capture, "@CAP@", --out, "@OUT@", --no-cache]
    out: "@OUT@"
    exit: 2
    message: read_noise
  - id: bit-depth-negative-validate
    setup: [{append: cap/capture.yaml, text: "metadata:\n  source: test\n  sensor: {bit_depth: -8}\n"}]
    argv: [validate, "@CAP@/capture.yaml"]
    exit: 2
    message: bit_depth
  - id: bit-depth-negative-run
    setup: [{append: cap/capture.yaml, text: "metadata:\n  source: test\n  sensor: {bit_depth: -8}\n"}]
    argv: [run, "@PIPES@/tiny.yaml", --capture, "@CAP@", --out, "@OUT@", --no-cache]
    out: "@OUT@"
    exit: 2
    message: bit_depth
  - id: vignetting-negative-validate
    setup: [{append: cap/capture.yaml, text: "metadata:\n  source: test\n  sensor: {vignetting: -10}\n"}]
    argv: [validate, "@CAP@/capture.yaml"]
    exit: 2
    message: vignetting
  - id: vignetting-negative-run
    setup: [{append: cap/capture.yaml, text: "metadata:\n  source: test\n  sensor: {vignetting: -10}\n"}]
    argv: [run, "@PIPES@/tiny.yaml", --capture, "@CAP@", --out, "@OUT@", --no-cache]
    out: "@OUT@"
    exit: 2
    message: vignetting
  - id: sensor-list-validate
    setup: [{append: cap/capture.yaml, text: "metadata:\n  source: test\n  sensor: [1, 2]\n"}]
    argv: [validate, "@CAP@/capture.yaml"]
    exit: 2
    message: sensor
  - id: sensor-list-run
    setup: [{append: cap/capture.yaml, text: "metadata:\n  source: test\n  sensor: [1, 2]\n"}]
    argv: [run, "@PIPES@/tiny.yaml", --capture, "@CAP@", --out, "@OUT@", --no-cache]
    out: "@OUT@"
    exit: 2
    message: sensor
  - id: sensor-string-validate
    setup: [{append: cap/capture.yaml, text: "metadata:\n  source: test\n  sensor: abc\n"}]
    argv: [validate, "@CAP@/capture.yaml"]
    exit: 2
    message: sensor
  - id: sensor-string-run
    setup: [{append: cap/capture.yaml, text: "metadata:\n  source: test\n  sensor: abc\n"}]
    argv: [run, "@PIPES@/tiny.yaml", --capture, "@CAP@", --out, "@OUT@", --no-cache]
    out: "@OUT@"
    exit: 2
    message: sensor
  - id: sensor-number-validate
    setup: [{append: cap/capture.yaml, text: "metadata:\n  source: test\n  sensor: 3\n"}]
    argv: [validate, "@CAP@/capture.yaml"]
    exit: 2
    message: sensor
  - id: sensor-number-run
    setup: [{append: cap/capture.yaml, text: "metadata:\n  source: test\n  sensor: 3\n"}]
    argv: [run, "@PIPES@/tiny.yaml", --capture, "@CAP@", --out, "@OUT@", --no-cache]
    out: "@OUT@"
    exit: 2
    message: sensor
  - id: vignetting-string-validate
    setup: [{append: cap/capture.yaml, text: "metadata:\n  source: test\n  sensor: {vignetting: '0.2'}\n"}]
    argv: [validate, "@CAP@/capture.yaml"]
    exit: 2
    message: vignetting
  - id: vignetting-string-run
    setup: [{append: cap/capture.yaml, text: "metadata:\n  source: test\n  sensor: {vignetting: '0.2'}\n"}]
    argv: [run, "@PIPES@/tiny.yaml", --capture, "@CAP@", --out, "@OUT@", --no-cache]
    out: "@OUT@"
    exit: 2
    message: vignetting
  - id: bit-depth-string-validate
    setup: [{append: cap/capture.yaml, text: "metadata:\n  source: test\n  sensor: {bit_depth: '8'}\n"}]
    argv: [validate, "@CAP@/capture.yaml"]
    exit: 2
    message: bit_depth
  - id: bit-depth-string-run
    setup: [{append: cap/capture.yaml, text: "metadata:\n  source: test\n  sensor: {bit_depth: '8'}\n"}]
    argv: [run, "@PIPES@/tiny.yaml", --capture, "@CAP@", --out, "@OUT@", --no-cache]
    out: "@OUT@"
    exit: 2
    message: bit_depth
  - id: white-level-1e-300-validate
    setup: [{append: cap/capture.yaml, text: "metadata:\n  source: test\n  sensor: {white_level: 1.0e-300}\n"}]
    argv: [validate, "@CAP@/capture.yaml"]
    exit: 2
    message: white_level
  - id: white-level-1e-300-run
    setup: [{append: cap/capture.yaml, text: "metadata:\n  source: test\n  sensor: {white_level: 1.0e-300}\n"}]
    argv: [run, "@PIPES@/tiny.yaml", --capture, "@CAP@", --out, "@OUT@", --no-cache]
    out: "@OUT@"
    exit: 2
    message: white_level
  - id: white-level-1e-300-plain-validate
    setup: [{append: cap/capture.yaml, text: "metadata:\n  source: test\n  sensor: {white_level: 1e-300}\n"}]
    argv: [validate, "@CAP@/capture.yaml"]
    exit: 2
    message: white_level
  - id: white-level-1e-300-plain-run
    setup: [{append: cap/capture.yaml, text: "metadata:\n  source: test\n  sensor: {white_level: 1e-300}\n"}]
    argv: [run, "@PIPES@/tiny.yaml", --capture, "@CAP@", --out, "@OUT@", --no-cache]
    out: "@OUT@"
    exit: 2
    message: white_level
  - id: sensor-valid-accepted
    setup: [{append: cap/capture.yaml, text: "metadata:\n  sensor: {read_noise: 0.002, shot_noise: 0.0004, white_level: 1.0, bit_depth: 8, vignetting: 0.3}\n"}]
    argv: [validate, "@CAP@/capture.yaml"]
    exit: 0
