# The emulator as containers: a Zenoh router (the eclipse/zenoh image), the realtime clock
# master and one container per service, all built from the project's Dockerfile and configured
# by environment variables (see `python -m services.<name> --help`). Realtime clock: every
# service waits for the clock master's beacons; the master sets t = 0 once all six are alive,
# so the containers may start in any order (docs/protocol.md, "The run's epoch").
#   docker compose up --build        # then, from the host: hil monitor --connect tcp/127.0.0.1:7447
# Measure a deployment: record it, then compute the metrics and figures from the recording:
#   hil record --connect tcp/127.0.0.1:7447 --for 120 deploy.mcap && hil report deploy.mcap --out deploy/
# To replace a service by a real device, remove (or scale to 0) its container and point the
# device at tcp/<host>:7447.
x-service: &service
  build: .
  depends_on: [zenoh]
  restart: on-failure
  environment: &env
    HIL_CONNECT: tcp/zenoh:7447
    HIL_MODE: client
    HIL_CLOCK: realtime
    HIL_SEED: "1"

services:
  zenoh:
    image: eclipse/zenoh:1.10.2  # the same release as the eclipse-zenoh Python package
    command: ["--no-multicast-scouting", "--listen", "tcp/0.0.0.0:7447"]
    ports: ["127.0.0.1:7447:7447"]
  clock:
    <<: *service
    command: ["services.clock"]
  ship:
    <<: *service
    command: ["services.ship"]
  plant:
    <<: *service
    command: ["services.plant"]
  acquisition:
    <<: *service
    command: ["services.acquisition"]
  localizer:
    <<: *service
    command: ["services.localizer"]
  controller:
    <<: *service
    command: ["services.controller"]
  modem:
    <<: *service
    command: ["services.modem"]
