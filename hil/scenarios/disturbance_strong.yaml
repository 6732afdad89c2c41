# NOT the paper's test: the `disturbance` scenario (Section IV-D) with the same current forces
# [350 N, 350 N, 350 N m] lasting 3 s instead of 1 s. Everything else (noise, model error:
# masses x 1.2, damping x 0.8, start, ship path, seed) is that of disturbance.yaml.
#
# Why it exists: under the paper's 1 s impulse neither controller leaves the connectivity cone
# (PD is pushed about 1.8 m, MPC about 0.4 m off the ship; the cone radius at 3.8 m depth is
# 2.194 m), so the restore time is 0.0 s for both and the paper's claim that the MPC restores
# the link much sooner than the PD cannot be checked. Keeping the forces and making the current
# last longer is the smallest change that pushes the PD out of the cone (3 s: about 4 m), so the
# restore time is measured. Run it by path:
#   hil compare hil/scenarios/disturbance_strong.yaml
name: disturbance_strong
description: As disturbance, but the 350 N / 350 N / 350 Nm current lasts 3 s instead of 1 s (not in the paper)
duration_s: 100.0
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
