# The emulator as containers: a Zenoh router (the eclipse/zenoh image), the realtime clock
# master and one container per service, all built from the project's Dockerfile and configured
# by environment variables (see `python -m services.<name> --help`). Realtime clock: every
# service waits for the clock master's beacons; the master sets t = 0 once every service is
# alive, so the containers may start in any order (docs/protocol.md, "The run's epoch").
# Secure by default (docs/security.md): every link is mutual TLS and the router and each
# service enforce the access-control policy generated from the topic table. Make the keys
# first (the router's certificate must name the host `zenoh` the services dial):
#   hil keys init keys --host zenoh  # ca.pem, NAME.pem + NAME.key, acl.json, zenohd.json5
#   docker compose up --build        # then, from the host:
#   hil monitor --connect tls/localhost:7447 --keys keys
# Measure a deployment: record it, then compute the metrics and figures from the recording:
#   hil record --connect tls/localhost:7447 --keys keys --for 120 deploy.mcap
#   hil report deploy.mcap --out deploy/
# To replace a service by a real device, remove (or scale to 0) its container, enrol the device
# (`hil keys add NAME --keys keys`, or give it keys/NAME.pem + NAME.key + ca.pem) and point it at
# tls/<host>:7447.
x-service: &service
  build: .
  depends_on: [zenoh]
  restart: on-failure
  volumes: ["./keys:/keys:ro"]
  environment: &env
    HIL_CONNECT: tls/zenoh:7447
    HIL_KEYS: /keys
    HIL_MODE: client
    HIL_CLOCK: realtime
    HIL_SEED: "1"

services:
  zenoh:
    image: eclipse/zenoh:1.10.2  # the same release as the eclipse-zenoh Python package
    command: ["-c", "/keys/zenohd.json5"]  # tls/0.0.0.0:7447, mTLS, the policy (hil keys)
    volumes: ["./keys:/keys:ro"]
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
  ship_modem:
    <<: *service
    command: ["services.ship_modem"]
