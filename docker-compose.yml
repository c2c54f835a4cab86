# sarbot in containers: one image (deploy/Dockerfile), two sides.
#   server:     DASHBOARD_TOKEN=... docker compose --profile server up -d   (page: https://127.0.0.1:8080/)
#   each robot: ROBOT_ID=r1 SERVER_ENDPOINT=tls/sar.example.org:7447 docker compose --profile robot up -d
# Both sides connect through the secured link: make the bundle first with
# `sarbot certs --out secrets --robots r1 --server-host sar.example.org --mount-dir /etc/sarbot/secure`.
# docs/deploy.md has the whole story (two machines, drivers, the official zenoh image).
name: sarbot

x-sarbot: &sarbot
  image: ${SARBOT_IMAGE:-sarbot/sarbot:local}
  build:
    context: .
    dockerfile: deploy/Dockerfile
  init: true
  restart: unless-stopped
  logging:
    driver: json-file
    options: { max-size: "10m", max-file: "3" }

# Healthchecks ask the service itself for its stats through zenoh (`sarbot get` exits 0
# only when the service answered), so "healthy" means alive, connected and responsive.
x-health: &health
  interval: 30s
  timeout: 10s
  retries: 3
  start_period: 60s

x-robot-env: &robot-env
  SARBOT_ROBOT_ID: ${ROBOT_ID:-r1}
  SARBOT_CONNECT: tcp/robot-router:7447
  SARBOT_ZENOH_CONFIG: /etc/sarbot/secure/robot-service.json5

x-robot-secrets: &robot-secrets
  type: bind
  source: ${SARBOT_SECRETS:-./secrets}/robots/${ROBOT_ID:-r1}
  target: /etc/sarbot/secure
  read_only: true

x-server-secrets: &server-secrets
  type: bind
  source: ${SARBOT_SECRETS:-./secrets}/server
  target: /etc/sarbot/secure
  read_only: true

# Services start in any order and keep retrying their router, so "started" is enough (and
# lets a router without a sarbot healthcheck, such as the official image, stand in).
x-robot-service: &robot-service
  <<: *sarbot
  profiles: [robot]
  environment: *robot-env
  volumes: [*robot-secrets]
  depends_on:
    robot-router: { condition: service_started }

# Drivers stand in for the replay on a real robot: `--profile robot --profile drivers
# up -d --scale replay=0`. Their settings (devices, files) come from sarbot.yaml in
# ROBOT_CONFIG; add `devices:` in a docker-compose.override.yml.
x-driver: &driver
  <<: *robot-service
  profiles: [drivers]
  volumes:
    - *robot-secrets
    - type: bind
      source: ${ROBOT_CONFIG:-./robot}
      target: /etc/sarbot/robot
      read_only: true

services:
  # --- robot side ------------------------------------------------------------------------
  robot-router:
    <<: *sarbot
    profiles: [robot]
    command: [router]
    environment:
      SARBOT_ROBOT_ID: ${ROBOT_ID:-r1}
      SARBOT_ZENOH_CONFIG: /etc/sarbot/secure/robot-router.json5
      SARBOT_LISTEN: tcp/0.0.0.0:7447
      SARBOT_CONNECT: ${SERVER_ENDPOINT:-tls/server-router:7447}
    volumes: [*robot-secrets]
    healthcheck:
      <<: *health
      # The router's own env points at its router config: ask as one of its clients.
      test: [CMD, env, SARBOT_ZENOH_CONFIG=/etc/sarbot/secure/robot-service.json5,
             SARBOT_CONNECT=tcp/127.0.0.1:7447, sarbot, get, "sar/${ROBOT_ID:-r1}/stats/router",
             --timeout, "2"]

  replay:
    <<: *robot-service
    # A recording (or the synthetic site) in place of the drivers. REPLAY_SOURCE is a path
    # under /recordings (RECORDINGS, mounted read-only) or sim:SCENE.yaml.
    command: [run, replay, --source, "${REPLAY_SOURCE:-sim:/app/deploy/scenes/default.yaml}"]
    restart: on-failure
    volumes:
      - *robot-secrets
      - type: bind
        source: ${RECORDINGS:-./recordings}
        target: /recordings
        read_only: true
        bind: { create_host_path: true }
    healthcheck:
      <<: *health
      test: [CMD, sarbot, get, "sar/${ROBOT_ID:-r1}/stats/replay", --timeout, "2"]

  lidar:
    <<: *robot-service
    command: [run, lidar]
    healthcheck:
      <<: *health
      test: [CMD, sarbot, get, "sar/${ROBOT_ID:-r1}/stats/lidar", --timeout, "2"]

  vision:
    <<: *robot-service
    command: [run, vision]
    healthcheck:
      <<: *health
      test: [CMD, sarbot, get, "sar/${ROBOT_ID:-r1}/stats/vision", --timeout, "2"]

  fusion:
    <<: *robot-service
    command: [run, fusion]
    healthcheck:
      <<: *health
      test: [CMD, sarbot, get, "sar/${ROBOT_ID:-r1}/stats/fusion", --timeout, "2"]

  uplink:
    <<: *robot-service
    command: [run, uplink]
    environment:
      <<: *robot-env
      SARBOT_OUTBOX_PATH: /var/lib/sarbot/outbox-${ROBOT_ID:-r1}.db
    volumes:
      - *robot-secrets
      - outbox:/var/lib/sarbot
    healthcheck:
      <<: *health
      test: [CMD, sarbot, get, "sar/${ROBOT_ID:-r1}/stats/uplink", --timeout, "2"]

  camera:
    <<: *driver
    command: [run, camera, --config, /etc/sarbot/robot/sarbot.yaml]
    healthcheck:
      <<: *health
      test: [CMD, sarbot, get, "sar/${ROBOT_ID:-r1}/stats/camera", --timeout, "2"]

  lidar3d:
    <<: *driver
    command: [run, lidar3d, --config, /etc/sarbot/robot/sarbot.yaml]
    healthcheck:
      <<: *health
      test: [CMD, sarbot, get, "sar/${ROBOT_ID:-r1}/stats/lidar3d", --timeout, "2"]

  lidar2d:
    <<: *driver
    command: [run, lidar2d, --config, /etc/sarbot/robot/sarbot.yaml]
    healthcheck:
      <<: *health
      test: [CMD, sarbot, get, "sar/${ROBOT_ID:-r1}/stats/lidar2d", --timeout, "2"]

  odom:
    <<: *driver
    command: [run, odom, --config, /etc/sarbot/robot/sarbot.yaml]
    healthcheck:
      <<: *health
      test: [CMD, sarbot, get, "sar/${ROBOT_ID:-r1}/stats/odom", --timeout, "2"]

  # --- server side -----------------------------------------------------------------------
  server-router:
    <<: *sarbot
    profiles: [server]
    command: [router]
    environment:
      SARBOT_SCOPE: center
      SARBOT_ZENOH_CONFIG: /etc/sarbot/secure/server-router.json5
      # TLS for the robots (published); plain TCP for the center's services (internal only).
      SARBOT_LISTEN: tls/0.0.0.0:7447,tcp/0.0.0.0:7448
    ports: ["${SERVER_TLS_PORT:-7447}:7447"]
    volumes: [*server-secrets]
    healthcheck:
      <<: *health
      test: [CMD, env, SARBOT_ZENOH_CONFIG=/etc/sarbot/secure/center-service.json5,
             SARBOT_CONNECT=tcp/127.0.0.1:7448, sarbot, get, sar/center/service/router/stats,
             --timeout, "2"]

  center:
    <<: *sarbot
    profiles: [server]
    command: [run, center]
    environment:
      SARBOT_CONNECT: tcp/server-router:7448
      SARBOT_ZENOH_CONFIG: /etc/sarbot/secure/center-service.json5
      SARBOT_DB_PATH: /var/lib/sarbot/center.db
    volumes:
      - *server-secrets
      - center-db:/var/lib/sarbot
    depends_on:
      server-router: { condition: service_started }
    healthcheck:
      <<: *health
      test: [CMD, sarbot, get, sar/center/service/center/stats, --timeout, "2"]

  dashboard:
    <<: *sarbot
    profiles: [server]
    # The commander's page and /metrics. Inside the container it must listen on every
    # interface, so it refuses to start without DASHBOARD_TOKEN (8+ characters); the port is
    # published on the host's loopback unless DASHBOARD_BIND says otherwise, over TLS with
    # the server's certificate from the bundle.
    command: [run, dashboard]
    environment:
      SARBOT_CONNECT: tcp/server-router:7448
      SARBOT_ZENOH_CONFIG: /etc/sarbot/secure/center-service.json5
      SARBOT_HOST: 0.0.0.0
      SARBOT_PORT: "8080"
      SARBOT_TOKEN: ${DASHBOARD_TOKEN:-}
      SARBOT_TLS_CERT: /etc/sarbot/secure/server.pem
      SARBOT_TLS_KEY: /etc/sarbot/secure/server.key
    ports: ["${DASHBOARD_BIND:-127.0.0.1}:${DASHBOARD_PORT:-8080}:8080"]
    volumes: [*server-secrets]
    depends_on:
      server-router: { condition: service_started }
    healthcheck:
      <<: *health
      test: [CMD, sarbot, get, sar/center/service/dashboard/stats, --timeout, "2"]

volumes:
  outbox:
  center-db:
