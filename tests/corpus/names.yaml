# Pipeline names become runs/<name>-<time>/ and --out names a folder: names that are no plain
# label, or too long for the file system, are exit 2 before anything is written.
family: names
cases:
  - id: name-with-nul
    setup: [{write_from: pipelines/tiny.yaml, to: work/p.yaml, old: "name: tiny",
             new: "name: \"ti@NUL@ny\""}]
    argv: [validate, "@WORK@/p.yaml"]
    exit: 2
    message: p.yaml
  - id: name-with-nul-run
    setup: [{write_from: pipelines/tiny.yaml, to: work/p.yaml, old: "name: tiny",
             new: "name: \"ti\\0ny\""}]
    argv: [run, "@WORK@/p.yaml", --capture, "@CAP@", --no-cache]
    exit: 2
    message: name
  - id: name-300-chars
    setup: [{write_from: pipelines/tiny.yaml, to: work/p.yaml, old: "name: tiny",
             new: "name: @A300@"}]
    argv: [run, "@WORK@/p.yaml", --capture, "@CAP@", --no-cache]
    exit: 2
    message: name
  - id: name-escaped-relative
    setup: [{write_from: pipelines/tiny.yaml, to: work/p.yaml, old: "name: tiny",
             new: "name: ../../escaped_rel"}]
    argv: [run, "@WORK@/p.yaml", --capture, "@CAP@", --no-cache]
    exit: 2
    message: name
  - id: name-escaped-absolute
    setup: [{write_from: pipelines/tiny.yaml, to: work/p.yaml, old: "name: tiny",
             new: "name: /tmp/escaped_abs"}]
    argv: [run, "@WORK@/p.yaml", --capture, "@CAP@", --no-cache]
    exit: 2
    message: name
  - id: name-escaped-absolute-validate
    setup: [{write_from: pipelines/tiny.yaml, to: work/p.yaml, old: "name: tiny",
             new: "name: /tmp/escaped_abs"}]
    argv: [validate, "@WORK@/p.yaml"]
    exit: 2
    message: name
  - id: out-300-chars
    argv: [run, "@PIPES@/tiny.yaml", --capture, "@CAP@", --out, "@OUTS@/@A300@", --no-cache]
    exit: 2
    message: "@A300@"
  - id: out-300-chars-nested
    argv: [run, "@PIPES@/tiny.yaml", --capture, "@CAP@", --out, "@OUTS@/@A300@/x", --no-cache]
    exit: 2
    message: "@A300@"
  - id: stem-is-no-label-but-name-is-made
    # without name:, the file stem with other characters turned into '_': a run
    setup: [{write_from: pipelines/tiny.yaml, to: "work/my pipeline (v2).yaml", old: "name: tiny\n",
             new: ""}]
    argv: [validate, "@WORK@/my pipeline (v2).yaml"]
    exit: 0
