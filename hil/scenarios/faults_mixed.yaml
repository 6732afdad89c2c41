# Fault scenario: a bit of everything, on several topics at once (used by the determinism
# test: the same spec and seed give the same run, bit for bit, in lockstep).
name: faults_mixed
description: Jitter, loss, duplication, reordering and corruption on several topics
duration_s: 100.0
seed: 1
faults:
  topics:
    buffer:
      drop_p: 0.05
      reorder_p: 0.05
      corrupt_p: 0.02
      corrupt: truncate
    nav:
      latency_ms: 20.0
      jitter_ms: 30.0
      jitter: exponential
      duplicate_p: 0.05
    telemetry:
      drop_p: 0.2
  rules:
    - topic: loc/fix
      t_from_s: 10.0
      t_to_s: 15.0
      latency_ms: 50.0
      jitter_ms: 20.0
      jitter: normal
      corrupt_p: 0.05
      corrupt: bitflip
      corrupt_bits: 3
