# auv-stack in containers: one image, one container per service, one network.
#
#   docker compose -f deploy/docker-compose.yml --profile sim up --build     # simulated robot
#   docker compose -f deploy/docker-compose.yml --profile robot up -d        # real Arduino
#
# Without a profile only the router, sensing, planner, actuation and the dashboard start
# (no bridge): pick `sim` or `robot`. The serial device of the robot profile defaults to
# /dev/ttyUSB0; an Arduino that shows up as /dev/ttyACM0:  AUV_SERIAL_DEVICE=/dev/ttyACM0.
# Configuration: ../config is mounted read-only at /etc/auv (the same path as on the robot
# without docker); every AUV_<SECTION>__<KEY> variable below overrides one key of it.

name: auv-stack

# Every container runs the same image; only the command differs.
x-image: &image
  image: ${AUV_IMAGE:-auv-stack:latest}
  build:
    context: ..
    dockerfile: deploy/Dockerfile

# What every container shares: image, restart policy, network, read-only config.
x-common: &common
  <<: *image
  restart: unless-stopped
  init: true
  networks: [auv]
  volumes:
    - ../config:/etc/auv:ro
  read_only: true
  tmpfs: [/tmp]
  cap_drop: [ALL]
  security_opt: ["no-new-privileges:true"]
  stop_grace_period: 10s

x-env: &env
  AUV_CONFIG: /etc/auv/auv0.toml

# A bus client: reaches the router by its service name, waits until it is healthy.
# (The TOML list form of AUV_BUS__CONNECT is what BusConfig.connect, a list, accepts.)
x-client-env: &client-env
  <<: *env
  AUV_BUS__MODE: client
  AUV_BUS__CONNECT: '["tcp/router:7447"]'

x-client: &client
  <<: *common
  depends_on:
    router:
      condition: service_healthy
      restart: true

services:
  router:
    <<: *common
    command: ["python", "-m", "services.router"]
    environment:
      <<: *env
      AUV_BUS__LISTEN: '["tcp/0.0.0.0:7447"]'
      # A Zenoh JSON5 file instead (it overrides AUV_BUS__LISTEN; see deploy/README.md):
      # AUV_BUS__ROUTER_CONFIG: /etc/zenoh/router.json5
    volumes:
      - ../config:/etc/auv:ro
      - ./zenoh:/etc/zenoh:ro
    ports:
      # Host-side tools (the `auv` CLI) on the robot itself; not exposed on the WiFi.
      - "127.0.0.1:7447:7447"
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - "import socket; socket.create_connection(('127.0.0.1', 7447), 2).close()"
      interval: 5s
      timeout: 3s
      retries: 5
      start_period: 5s

  sensing:
    <<: *client
    command: ["python", "-m", "services.sensing"]
    environment:
      <<: *client-env

  planner:
    <<: *client
    command: ["python", "-m", "services.planner"]
    environment:
      <<: *client-env

  actuation:
    <<: *client
    command: ["python", "-m", "services.actuation"]
    environment:
      <<: *client-env

  dashboard:
    <<: *client
    command: ["python", "-m", "dashboard"]
    environment:
      <<: *client-env
      AUV_DASHBOARD__HOST: 0.0.0.0
      AUV_DASHBOARD__PORT: "8000"
      AUV_DASHBOARD__VISER_PORT: "8080"
      # /etc/auv is read-only here: the generated API token lives in a named volume.
      AUV_DASHBOARD__TOKEN_FILE: /var/lib/auv/dashboard-token
    volumes:
      - ../config:/etc/auv:ro
      - dashboard-state:/var/lib/auv
    ports:
      - "8000:8000"   # HTTP API and page
      - "8080:8080"   # viser 3D view

  # ---- profile "robot": the bridge on the real serial link ----
  bridge:
    <<: *client
    profiles: [robot]
    command: ["python", "-m", "services.bridge"]
    environment:
      <<: *client-env
      AUV_BRIDGE__PORT: /dev/ttyUSB0
    devices:
      - "${AUV_SERIAL_DEVICE:-/dev/ttyUSB0}:/dev/ttyUSB0"
    group_add: [dialout]

  # ---- profile "sim": the simulated robot and a bridge on its TCP socket ----
  sim:
    <<: *client
    profiles: [sim]
    command: ["python", "-m", "services.sim"]
    environment:
      <<: *client-env
      # Serve the wire protocol to the other containers, not only to loopback.
      AUV_SIM__DEVICE__TCP_HOST: 0.0.0.0
      AUV_SIM__DEVICE__TCP_PORT: "5760"
    expose: ["5760"]

  bridge-sim:
    <<: *client
    profiles: [sim]
    command: ["python", "-m", "services.bridge"]
    environment:
      <<: *client-env
      AUV_BRIDGE__PORT: socket://sim:5760
    depends_on:
      router:
        condition: service_healthy
        restart: true
      sim:
        condition: service_started

networks:
  auv:
    driver: bridge

volumes:
  dashboard-state:
