# Optical data offload (issue 14; docs/offload.md): disturbance_strong (the 350 N / 350 N /
# 350 N m current lasts 3 s from t = 30 s and pushes the PD out of the cone) while a sidescan
# sonar records 50 MB at 20 Mbit/s from t = 20 s to t = 40 s into the AUV's storage. The AUV's
# modem sends it to the ship's over the optical link with a selective-repeat ARQ; acks come
# back on the acoustic link (one a second, 0.5 s late). On top of that:
#   - a 2 s optical blackout (every frame sent in [24, 26) s is lost),
#   - the AUV's modem is killed at 27 s and restarted 1 s later (from its send journal),
#   - the ship's modem is killed at 36 s and restarted 1 s later (from its receive journal).
# The run is long enough for everything to drain: data.lost_bytes and
# data.duplicates_delivered must be 0 and the transfer verified by SHA-256.
name: offload
description: disturbance_strong + 50 MB sonar offload (20 Mbit/s), 2 s optical blackout, both modems killed and restarted
duration_s: 60.0
seed: 1
ship:
  path:
    control_points_m: [[0, 0], [10, 15], [25, -5], [40, 10]]
    duration_s: 100.0
plant:
  start_x_m: 5.0
  start_y_m: -5.0
  depth_m: 3.8
  mass_factor: 1.2
  damping_factor: 0.8
  disturbances:
    - {t_s: 30.0, duration_s: 3.0, tau_w: [350.0, 350.0, 350.0]}
  nav_noise:
    heading_std_deg: 0.5
    yaw_rate_std_rps: 0.002
    velocity_std_mps: 0.01
    depth_std_m: 0.02
acquisition:
  channel:
    snr_db: 15.0
    phase_uncertainty_std_rad: 0.02
localizer:
  core:
    phase_uncertainty_std_rad: 0.02
controller:
  law: pd
offload:
  enabled: true
  source: synthetic
  rate_bps: 20000000.0
  total_bytes: 50000000
  transfer_bytes: 50000000
  start_s: 20.0
  storage_limit_bytes: 67108864
  return_channel: acoustic
faults:
  topics:
    frames:
      blackouts: [[24.0, 26.0]]
  services:
    modem: {kill_at_s: [27.0], restart: on-failure, restart_delay_s: 1.0}
    ship_modem: {kill_at_s: [36.0], restart: on-failure, restart_delay_s: 1.0}
