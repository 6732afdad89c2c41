# Fault scenario: bursty loss of fixes (Gilbert-Elliott: a burst starts with probability 0.02
# per fix and lasts 1 / r = 5 fixes on average, losing 90 % of them) plus a 2 s blackout of
# the fix link at t = 20 s. The controller's watchdog (controller.watchdog_s, 0.5 s) trips in
# the blackout, the vehicle brakes (ControlMode.SAFE), and tracking resumes when fixes return.
name: faults_bursts
description: Gilbert-Elliott bursts and a 2 s blackout on the fixes
duration_s: 100.0
seed: 1
faults:
  topics:
    fix:
      burst: {p: 0.02, r: 0.2, loss_good: 0.0, loss_bad: 0.9}
      blackouts: [[20.0, 22.0]]
