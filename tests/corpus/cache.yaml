# Stage-cache entries that are no regular file (issue 16): a FIFO hung the run, a payload linked
# to /dev/zero grew to 23 GB. The cache never fails a run: each entry is a miss with a warning,
# the stages recompute, exit 0, in bounded memory. Fresh processes, 30 s timeout.
family: cache
cases:
  - id: entry-json-a-fifo
    subprocess: true
    setup: [{cache: populated}, {cache_file: entry.json, becomes: fifo}]
    argv: [run, "@PIPES@/tiny.yaml", --capture, "@CAP@", --out, "@OUT@", --no-debug]
    out: "@OUT@"
    exit: 0
  - id: npz-a-fifo
    subprocess: true
    setup: [{cache: populated}, {cache_file: npz, becomes: fifo}]
    argv: [run, "@PIPES@/tiny.yaml", --capture, "@CAP@", --out, "@OUT@", --no-debug]
    out: "@OUT@"
    exit: 0
  - id: npz-linked-to-dev-zero
    subprocess: true
    setup: [{cache: populated}, {cache_file: npz, becomes: devzero}]
    argv: [run, "@PIPES@/tiny.yaml", --capture, "@CAP@", --out, "@OUT@", --no-debug]
    out: "@OUT@"
    exit: 0
  - id: entry-json-linked-to-dev-zero
    subprocess: true
    setup: [{cache: populated}, {cache_file: entry.json, becomes: devzero}]
    argv: [run, "@PIPES@/tiny.yaml", --capture, "@CAP@", --out, "@OUT@", --no-debug]
    out: "@OUT@"
    exit: 0
  - id: entry-json-a-folder
    setup: [{cache: populated}, {cache_file: entry.json, becomes: folder}]
    argv: [run, "@PIPES@/tiny.yaml", --capture, "@CAP@", --out, "@OUT@", --no-debug]
    out: "@OUT@"
    exit: 0
