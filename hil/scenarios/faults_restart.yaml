# Fault scenario: the localizer is killed (SIGKILL) at t = 40 s and restarted 1 s later.
# In lockstep the launcher stands in for it while it is down (a proxy done that repeats the
# put counts it had reached), so the clock keeps ticking; the new process rejoins at the
# current tick with a fresh Kalman filter. No fixes for 1 s: the controller's watchdog trips,
# the vehicle brakes, then tracking resumes.
name: faults_restart
description: Localizer killed at 40 s and restarted after 1 s
duration_s: 100.0
seed: 1
faults:
  services:
    localizer:
      kill_at_s: [40.0]
      restart: on-failure
      restart_delay_s: 1.0
