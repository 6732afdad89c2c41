# Section IV-D: the robust test. The nominal run plus an ocean-current impulse of
# [350 N, 350 N, 350 N m] at t = 30 s for 1 s, measurement noise (acoustic SNR 15 dB, a phase
# uncertainty per hydrophone, noisy navigation sensors) and model error.
#
# Model error (plant vs. the controller's nominal Table III model): every mass x 1.2 and every
# damping coefficient x 0.8 (mass_factor, damping_factor), i.e.
#   m11 120 -> 144 kg, m22 300 -> 360 kg, m33 96 -> 115.2 kg m^2,
#   d11 70 + 100|u| -> 56 + 80|u|, d22 100 + 200|v| -> 80 + 160|v|, d33 50 + 100|r| -> 40 + 80|r|.
# The paper gives no figure for its "model parameter error"; 20 % on both is our choice.
#
# The localizer is told the per-hydrophone phase uncertainty (0.02 rad, drawn fresh for each
# buffer by the acquisition): without it its fix covariance is the CRB alone (0.008 rad phase
# std at 15 dB and 500 samples, 2.7 times too small), and its Kalman gate rejects about half
# of the (good) fixes for both controllers.
#
# With these values neither controller is pushed out of the cone by the impulse (PD about
# 1.8 m, MPC about 0.4 m off the ship, the cone radius at 3.8 m depth is 2.194 m), so the
# restore time is 0.0 s for both: see docs/results.md.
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
localizer:
  core:
    phase_uncertainty_std_rad: 0.02
controller:
  law: pd
