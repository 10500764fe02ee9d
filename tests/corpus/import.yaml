# `difftex import --log`: rows shorter than the header, a CSV field over csv's limit, logs that
# are a FIFO or a device (which hung or read forever): exit 2 naming the file.
family: import
cases:
  - id: log-rows-shorter-than-header
    setup:
      - {photos: work/photos}
      - {write: work/short.csv, text: "# exported\ntimestamp_ns,x,y,z,w\n0,0.1,0.1,0.1\n10000000,0.1,0.1,0.1\n20000000,0.1,0.1,0.1\n"}
    argv: [import, "@WORK@/photos", --out, "@OUT@", --log, "@WORK@/short.csv"]
    out: "@OUT@"
    exit: 2
    message: [short.csv, line 3]
  - id: log-field-over-csv-limit
    setup:
      - {photos: work/photos}
      - {write: work/field.csv, text: "timestamp_ns,x,y,z,w\n0,0,0,0,1\n\n1@FIELD@,0,0,0,1\n"}
    argv: [import, "@WORK@/photos", --out, "@OUT@", --log, "@WORK@/field.csv"]
    out: "@OUT@"
    exit: 2
    message: [field.csv, line 4]
  - id: log-is-a-fifo
    subprocess: true
    setup: [{photos: work/photos}, {mkfifo: work/log.csv}]
    argv: [import, "@WORK@/photos", --out, "@OUT@", --log, "@WORK@/log.csv"]
    out: "@OUT@"
    exit: 2
    message: [log.csv, FIFO]
  - id: log-is-dev-zero
    subprocess: true
    setup: [{photos: work/photos}]
    argv: [import, "@WORK@/photos", --out, "@OUT@", --log, /dev/zero]
    out: "@OUT@"
    exit: 2
    message: /dev/zero
  - id: log-is-a-link-to-dev-zero
    subprocess: true
    setup: [{photos: work/photos}, {symlink: work/zero.csv, target: /dev/zero}]
    argv: [import, "@WORK@/photos", --out, "@OUT@", --log, "@WORK@/zero.csv"]
    out: "@OUT@"
    exit: 2
    message: zero.csv
  - id: log-is-a-folder
    setup: [{photos: work/photos}, {mkdir: work/logdir.csv}]
    argv: [import, "@WORK@/photos", --out, "@OUT@", --log, "@WORK@/logdir.csv"]
    out: "@OUT@"
    exit: 2
    message: logdir.csv
  - id: import-without-log
    setup: [{photos: work/photos}]
    argv: [import, "@WORK@/photos", --out, "@OUT@"]
    out: "@OUT@"
    exit: 0
