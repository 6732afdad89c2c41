# A fleet (docs/fleet.md): four AUVs around the one ship of the nominal scenario, the
# paper's future work. The vehicles share the connectivity cone in depth layers (the plant
# holds its depth, so the layers keep them apart by at least 1.2 m against a 1.0 m limit),
# the ship's one optical receiver in 0.5 s turns, and the ship's acoustic acks in 1 s turns.
# Each vehicle runs its own plant, acquisition, localizer, controller and modems under its
# own id (keys hil/auvN/...); the ship and the clock are shared (keys hil/fleet/...).
# Sections at the top apply to every vehicle; an entry's keys win over them.
name: fleet4
description: Four AUVs in depth layers (2.3 to 6.5 m) around one ship on the nominal curve
duration_s: 100.0
seed: 1
ship:
  path:
    control_points_m: [[0, 0], [10, 15], [25, -5], [40, 10]]
    duration_s: 100.0
  beacon_freq_hz: 100.0
plant:
  start_yaw_deg: 0.0
acquisition:
  channel:
    snr_db: 30.0
controller:
  law: pd
fleet:
  shared_id: fleet
  optical_slot_s: 0.5
  separation_limit_m: 1.0
vehicles:
  - id: auv1              # the paper's vehicle: 3.8 m, starting 8.03 m from the ship
    plant: {start_x_m: 5.0, start_y_m: -5.0, depth_m: 3.8}
  - id: auv2
    plant: {start_x_m: -5.0, start_y_m: -5.0, depth_m: 2.3}
  - id: auv3
    plant: {start_x_m: -5.0, start_y_m: 5.0, depth_m: 5.3}
  - id: auv4
    plant: {start_x_m: 5.0, start_y_m: 5.0, depth_m: 6.5}
