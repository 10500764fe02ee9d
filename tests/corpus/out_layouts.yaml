# OUT holding files difftex did not write (issue 16): refused with exit 2 before anything in
# OUT is touched, with or without --overwrite; no user file is ever lost.
family: out-layouts
cases:
  - id: foreign-staging-file
    setup: [{write: outs/X/.difftex-staging/p.txt, text: "p\n"}]
    argv: [run, "@PIPES@/tiny.yaml", --capture, "@CAP@", --out, "@OUT@", --no-cache]
    out: "@OUT@"
    exit: 2
    message: [.difftex-staging, p.txt]
  - id: foreign-staging-file-overwrite
    setup: [{write: outs/X/.difftex-staging/p.txt, text: "p\n"}]
    argv: [run, "@PIPES@/tiny.yaml", --capture, "@CAP@", --out, "@OUT@", --no-cache, --overwrite]
    out: "@OUT@"
    exit: 2
    message: [.difftex-staging, p.txt]
  - id: debug-notes-no-report-overwrite
    setup:
      - {write: outs/X/debug/my_notes.txt, text: "my notes\n"}
      - {write: outs/X/debug/src/main.c, text: "int main(void) { return 0; }\n"}
    argv: [run, "@PIPES@/tiny.yaml", --capture, "@CAP@", --out, "@OUT@", --no-cache, --overwrite]
    out: "@OUT@"
    exit: 2
    message: "@OUT@"
  - id: debug-notes-no-report
    setup:
      - {write: outs/X/debug/my_notes.txt, text: "my notes\n"}
      - {write: outs/X/debug/src/main.c, text: "int main(void) { return 0; }\n"}
    argv: [run, "@PIPES@/tiny.yaml", --capture, "@CAP@", --out, "@OUT@", --no-cache]
    out: "@OUT@"
    exit: 2
    message: "@OUT@"
  - id: hand-written-report-overwrite
    setup:
      - {write: outs/X/report.json, text: "{\"difftex_report\": 1}\n"}
      - {write: outs/X/debug/keep.txt, text: "keep\n"}
    argv: [run, "@PIPES@/tiny.yaml", --capture, "@CAP@", --out, "@OUT@", --no-cache, --overwrite]
    out: "@OUT@"
    exit: 2
    message: report.json
  - id: hand-written-report
    setup:
      - {write: outs/X/report.json, text: "{\"difftex_report\": 1}\n"}
      - {write: outs/X/debug/keep.txt, text: "keep\n"}
    argv: [run, "@PIPES@/tiny.yaml", --capture, "@CAP@", --out, "@OUT@", --no-cache]
    out: "@OUT@"
    exit: 2
    message: report.json
  - id: report-json-a-folder-overwrite
    setup: [{write: outs/X/report.json/inside.txt, text: "mine\n"}]
    argv: [run, "@PIPES@/tiny.yaml", --capture, "@CAP@", --out, "@OUT@", --no-cache, --overwrite]
    out: "@OUT@"
    exit: 2
    message: report.json
  - id: texture-png-a-folder-overwrite
    setup: [{write: outs/X/texture.png/inside.txt, text: "mine\n"}]
    argv: [run, "@PIPES@/tiny.yaml", --capture, "@CAP@", --out, "@OUT@", --no-cache, --overwrite]
    out: "@OUT@"
    exit: 2
    message: texture.png
  - id: texture-png-an-empty-folder-overwrite
    setup: [{mkdir: outs/X/texture.png}]
    argv: [run, "@PIPES@/tiny.yaml", --capture, "@CAP@", --out, "@OUT@", --no-cache, --overwrite]
    out: "@OUT@"
    exit: 2
    message: texture.png
  - id: debug-a-file-overwrite
    setup: [{write: outs/X/debug, text: "a file called debug\n"}]
    argv: [run, "@PIPES@/tiny.yaml", --capture, "@CAP@", --out, "@OUT@", --no-cache, --overwrite]
    out: "@OUT@"
    exit: 2
    message: debug
  - id: debug-a-symlink-overwrite
    setup: [{mkdir: outside/debug-target}, {write: outside/debug-target/theirs.txt, text: "x\n"},
            {symlink: outs/X/debug, target: "@ROOT@/outside/debug-target"}]
    argv: [run, "@PIPES@/tiny.yaml", --capture, "@CAP@", --out, "@OUT@", --no-cache, --overwrite]
    out: "@OUT@"
    exit: 2
    message: debug
  - id: debug-a-symlink
    setup: [{mkdir: outside/debug-target}, {write: outside/debug-target/theirs.txt, text: "x\n"},
            {symlink: outs/X/debug, target: "@ROOT@/outside/debug-target"}]
    argv: [run, "@PIPES@/tiny.yaml", --capture, "@CAP@", --out, "@OUT@", --no-cache]
    out: "@OUT@"
    exit: 2
    message: debug
  - id: staging-a-symlink-overwrite
    setup: [{symlink: outs/X/.difftex-staging, target: "@ROOT@/outside"}]
    argv: [run, "@PIPES@/tiny.yaml", --capture, "@CAP@", --out, "@OUT@", --no-cache, --overwrite]
    out: "@OUT@"
    exit: 2
    message: .difftex-staging
  - id: lock-a-symlink-overwrite
    setup: [{symlink: outs/X/.difftex-lock, target: "@ROOT@/outside/victim.txt"}]
    argv: [run, "@PIPES@/tiny.yaml", --capture, "@CAP@", --out, "@OUT@", --no-cache, --overwrite]
    out: "@OUT@"
    exit: 2
    message: .difftex-lock
  - id: notes-beside-overwrite
    setup: [{write: outs/X/notes.txt, text: "mine\n"}]
    argv: [run, "@PIPES@/tiny.yaml", --capture, "@CAP@", --out, "@OUT@", --no-cache, --overwrite]
    out: "@OUT@"
    exit: 2
    message: notes.txt
  - id: empty-out-runs
    # the one executed run of this family: an empty OUT the user made is used
    setup: [{mkdir: outs/X}]
    argv: [run, "@PIPES@/tiny.yaml", --capture, "@CAP@", --out, "@OUT@", --no-cache, --no-debug]
    out: "@OUT@"
    exit: 0
