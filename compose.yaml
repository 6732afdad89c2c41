# The emulator as containers: a Zenoh router (the eclipse/zenoh image) and one container per
# service, all built from the project's Dockerfile and configured by environment variables
# (see `python -m services.<name> --help`). Realtime clock: every service starts at once.
#   docker compose up --build        # then, from the host: hil monitor --connect tcp/127.0.0.1:7447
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
    HIL_START: immediately
    HIL_SEED: "1"

services:
  zenoh:
    image: eclipse/zenoh:1.10.2  # the same release as the eclipse-zenoh Python package
    command: ["--no-multicast-scouting", "--listen", "tcp/0.0.0.0:7447"]
    ports: ["127.0.0.1:7447:7447"]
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
  ship_modem:
    <<: *service
    command: ["services.ship_modem"]
