# Fault scenario: every fix reaches the controller 200 ms late (in simulated time in
# lockstep: a fix sent at tick t arrives at the first tick >= t + 0.2 s, i.e. 4 periods
# later), with a little jitter that never reorders fixes (fifo).
name: faults_latency
description: Nominal run with 200 ms latency (+-10 ms uniform jitter, FIFO) on the fixes
duration_s: 100.0
seed: 1
faults:
  topics:
    fix:
      latency_ms: 200.0
      jitter_ms: 10.0
      jitter: uniform
      fifo: true
