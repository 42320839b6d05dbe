# colonypick on one machine with Docker Compose v2: one image, one service per container.
#
#   docker compose --profile sim up           # the firmware in simavr and the rendered camera
#   docker compose --profile hardware up      # the real arm (/dev/ttyACM0) and camera (/dev/video0)
#   docker compose -f compose.yaml -f compose.gpu.yaml --profile hardware up   # vision on a GPU
#   docker compose run --rm orchestrator colonypick run --connect tcp/router:7447
#   docker compose -f compose.yaml -f compose.secure.yaml --profile sim up   # mTLS + access
#       control: COLONYPICK_SECURE_DIR=the folder of `colonypick secure init` (compose.secure.yaml)
#
# Every service is a Zenoh client of the router (multicast scouting off, shared memory off: the
# containers do not share an IPC namespace). Two-machine deployment: docs/deployment.md.
name: colonypick

x-service: &service
  image: ${COLONYPICK_IMAGE:-colonypick:latest}
  build:
    context: .
    dockerfile: Dockerfile
  restart: unless-stopped
  init: true
  ipc: private
  depends_on:
    router:
      condition: service_started
  environment:
    # Every service's bus section (services/common/config.py applies COLONYPICK_BUS__* to all).
    COLONYPICK_BUS__STATION: ${COLONYPICK_STATION:-local}
    COLONYPICK_BUS__SHARED_MEMORY: "false"
    COLONYPICK_BUS__MULTICAST_SCOUTING: "false"
    PYTHONUNBUFFERED: "1"
  volumes:
    - ./config:/app/config:ro
  stop_grace_period: 10s

services:
  router:
    # The project's own router (zenoh-python in router mode). The eclipse/zenoh image works too:
    #   image: eclipse/zenoh:1.4.0
    #   command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
    image: ${COLONYPICK_IMAGE:-colonypick:latest}
    build:
      context: .
      dockerfile: Dockerfile
    command: ["colonypick", "router", "--listen", "tcp/0.0.0.0:7447"]
    restart: unless-stopped
    init: true
    ipc: private
    ports:
      - "7447:7447"
    environment:
      COLONYPICK_BUS__SHARED_MEMORY: "false"

  camera:
    <<: *service
    profiles: ["hardware"]
    command: ["colonypick", "serve", "camera", "--connect", "tcp/router:7447"]
    devices:
      - /dev/video0:/dev/video0

  arm:
    <<: *service
    profiles: ["hardware"]
    command: ["colonypick", "serve", "arm", "--connect", "tcp/router:7447"]
    devices:
      - /dev/ttyACM0:/dev/ttyACM0
    group_add:
      - dialout

  camera-sim:
    <<: *service
    profiles: ["sim"]
    command: ["colonypick", "serve", "camera", "--sim", "--connect", "tcp/router:7447"]

  arm-sim:
    # The real compiled firmware running in simavr behind a pty, started by the arm service.
    <<: *service
    profiles: ["sim"]
    command: ["colonypick", "serve", "arm", "--sim", "--connect", "tcp/router:7447"]

  vision:
    <<: *service
    # on the CPU here; compose.gpu.yaml gives it an NVIDIA GPU on a box with the container toolkit
    command: ["colonypick", "serve", "vision", "--connect", "tcp/router:7447"]

  ik:
    <<: *service
    command: ["colonypick", "serve", "ik", "--connect", "tcp/router:7447"]

  orchestrator:
    <<: *service
    command: ["colonypick", "serve", "orchestrator", "--connect", "tcp/router:7447"]
    volumes:
      - ./config:/app/config:ro
      - runs:/app/runs

volumes:
  runs: {}
