# Section IV-C: nominal tracking. The ship follows a cubic Bezier curve for 100 s; no
# disturbance, no model error, ideal navigation sensors. Every key is optional; see
# services/<name>/service.py for each section's fields and their meaning.
name: nominal
description: Ship on a cubic Bezier curve, no disturbance (paper Section IV-C)
duration_s: 100.0
seed: 1
ship:
  path:
    control_points_m: [[0, 0], [10, 15], [25, -5], [40, 10]]
    duration_s: 100.0
  beacon_freq_hz: 100.0
plant:
  start_x_m: 5.0
  start_y_m: -5.0
  start_yaw_deg: 0.0
  depth_m: 3.8
acquisition:
  channel:
    snr_db: 30.0
controller:
  law: pd
# processes:             # default: one process per service; `hil run --group` overrides
#   groups: [[acquisition, localizer, controller]]   # or [[all]]: one process, same series
