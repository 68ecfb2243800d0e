# dualcan on Docker Compose. Run from this directory (docker/) or pass -f docker/compose.yaml.
#
#   docker compose up --build                      # bus + emulator + controller (default)
#   docker compose up --build --exit-code-from controller   # ... and stop when it ends
#   docker compose --profile montecarlo run --rm montecarlo
#   sudo ./setup-vcan.sh && docker compose --profile vcan up emulator-vcan controller-vcan
#
# Networking. The default stack talks over python-can-remote on the private,
# internal network `canbus`: the bus server binds 0.0.0.0 *inside its container*
# so the other containers can reach it as ws://bus:54701/, but no port is published
# to the host (`expose` only, never `ports`) and the network is `internal` (no route
# to the outside). Every client presents the bus's token (docs/protocol.md): the bus
# writes it, mode 0600, to the volume `bus-token`, which the nodes mount read-only and
# name in $DUALCAN_BUS_TOKEN_FILE. The vcan profile uses the host's network namespace, because a
# kernel vcan/can interface lives there; it opens no socket but raw CAN.
# See README.md beside this file.

name: dualcan

x-dualcan: &dualcan
  image: dualcan:0.1.0
  build:
    context: ..
    dockerfile: docker/Dockerfile
  init: true
  restart: "no"
  stop_grace_period: 10s
  cap_drop: [ALL]
  security_opt: ["no-new-privileges:true"]

x-node-health: &node-health
  interval: 5s
  timeout: 3s
  start_period: 20s
  retries: 3

services:
  bus:
    <<: *dualcan
    command:
      - bus
      - --host
      - 0.0.0.0
      - --port
      - "54701"
      - --token-file
      - /run/dualcan-token/bus.token
      - --status-file
      - /run/dualcan/status.json
    expose: ["54701"]
    networks: [canbus]
    volumes:
      - bus-token:/run/dualcan-token
    tmpfs: [/data]  # writes nothing there: no anonymous volume for the image's VOLUME
    healthcheck:
      <<: *node-health
      test: ["CMD", "python", "-m", "hil.health", "/run/dualcan/status.json", "--node", "bus"]

  emulator:
    <<: *dualcan
    command:
      - emulator
      - --interface
      - remote
      - --channel
      - ws://bus:54701/
      - --clock
      - realtime
      - --period
      - 50ms
      - --seed
      - "1"
      - --status-file
      - /run/dualcan/status.json
    environment:
      DUALCAN_BUS_TOKEN_FILE: /run/dualcan-token/bus.token
    networks: [canbus]
    tmpfs: [/data]
    volumes:
      - bus-token:/run/dualcan-token:ro
    depends_on:
      bus:
        condition: service_healthy
    healthcheck:
      <<: *node-health
      test: ["CMD", "python", "-m", "hil.health", "/run/dualcan/status.json", "--node", "emulator"]

  controller:
    <<: *dualcan
    command:
      - controller
      - --interface
      - remote
      - --channel
      - ws://bus:54701/
      - --mode
      - dual
      - --clock
      - realtime
      - --period
      - 50ms
      - --seconds
      - "180"
      - --seed
      - "1"
      - --status-file
      - /run/dualcan/status.json
    environment:
      DUALCAN_BUS_TOKEN_FILE: /run/dualcan-token/bus.token
    networks: [canbus]
    volumes:
      - dualcan-data:/data
      - bus-token:/run/dualcan-token:ro
    depends_on:
      bus:
        condition: service_healthy
      emulator:
        condition: service_healthy
    healthcheck:
      <<: *node-health
      test: ["CMD", "python", "-m", "hil.health", "/run/dualcan/status.json", "--node", "controller"]

  montecarlo:
    <<: *dualcan
    profiles: [montecarlo]
    command:
      - montecarlo
      - --trials
      - "100"
      - --seconds
      - "180"
      - --modes
      - hce,cautious,dual,tna
      - --out
      - /data/montecarlo
      - --resume
    network_mode: none
    volumes:
      - dualcan-data:/data
    healthcheck:
      disable: true

  emulator-vcan:
    <<: *dualcan
    profiles: [vcan]
    command:
      - emulator
      - --interface
      - socketcan
      - --channel
      - vcan0
      - --clock
      - realtime
      - --period
      - 10ms
      - --seed
      - "1"
      - --status-file
      - /run/dualcan/status.json
    network_mode: host
    tmpfs: [/data]
    healthcheck:
      <<: *node-health
      test: ["CMD", "python", "-m", "hil.health", "/run/dualcan/status.json", "--node", "emulator"]

  controller-vcan:
    <<: *dualcan
    profiles: [vcan]
    command:
      - controller
      - --interface
      - socketcan
      - --channel
      - vcan0
      - --mode
      - dual
      - --clock
      - realtime
      - --period
      - 10ms
      - --seconds
      - "180"
      - --seed
      - "1"
      - --status-file
      - /run/dualcan/status.json
    network_mode: host
    volumes:
      - dualcan-data:/data
    depends_on:
      emulator-vcan:
        condition: service_healthy
    healthcheck:
      <<: *node-health
      test: ["CMD", "python", "-m", "hil.health", "/run/dualcan/status.json", "--node", "controller"]

networks:
  canbus:
    internal: true

volumes:
  bus-token:
  dualcan-data:
