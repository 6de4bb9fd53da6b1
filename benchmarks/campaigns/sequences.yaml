# bench_sequences on Ray: 20 seeded random sequences of 4 clicks (point, wheel and handle
# modes) through the running example at 640x360; `python -m benchmarks.bench_sequences --from
# DIR` prints their force and outcome table.
name: sequences
base:
  resolution: 640x360
axes:
  case:
    - {kind: sequence, sequence: 0, clicks: 4}
    - {kind: sequence, sequence: 1, clicks: 4}
    - {kind: sequence, sequence: 2, clicks: 4}
    - {kind: sequence, sequence: 3, clicks: 4}
    - {kind: sequence, sequence: 4, clicks: 4}
    - {kind: sequence, sequence: 5, clicks: 4}
    - {kind: sequence, sequence: 6, clicks: 4}
    - {kind: sequence, sequence: 7, clicks: 4}
    - {kind: sequence, sequence: 8, clicks: 4}
    - {kind: sequence, sequence: 9, clicks: 4}
    - {kind: sequence, sequence: 10, clicks: 4}
    - {kind: sequence, sequence: 11, clicks: 4}
    - {kind: sequence, sequence: 12, clicks: 4}
    - {kind: sequence, sequence: 13, clicks: 4}
    - {kind: sequence, sequence: 14, clicks: 4}
    - {kind: sequence, sequence: 15, clicks: 4}
    - {kind: sequence, sequence: 16, clicks: 4}
    - {kind: sequence, sequence: 17, clicks: 4}
    - {kind: sequence, sequence: 18, clicks: 4}
    - {kind: sequence, sequence: 19, clicks: 4}
max_retries: 1
