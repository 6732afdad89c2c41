# Section IV-D: the robust test. The nominal run plus an ocean-current impulse of
# [350 N, 350 N, 350 N m] at t = 30 s for 1 s, measurement noise (acoustic SNR 15 dB, a phase
# uncertainty per hydrophone, noisy navigation sensors) and model error: the plant's masses
# are 20 % above and its damping 20 % below the nominal values the controller uses.
name: disturbance
description: Impulse 350 N / 350 N / 350 Nm at 30 s for 1 s, sensor noise, model error (Section IV-D)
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
    - {t_s: 30.0, duration_s: 1.0, tau_w: [350.0, 350.0, 350.0]}
  nav_noise:
    heading_std_deg: 0.5
    yaw_rate_std_rps: 0.002
    velocity_std_mps: 0.01
    depth_std_m: 0.02
acquisition:
  channel:
    snr_db: 15.0
    phase_uncertainty_std_rad: 0.02
controller:
  law: pd
