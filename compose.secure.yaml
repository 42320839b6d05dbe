# The stack behind mTLS and the deny-by-default access control of `colonypick secure init`: an
# override of compose.yaml. Make the folder once, then name it (an absolute path) for compose:
#
#   colonypick secure init --dir "$PWD/lab-secure" --host JETSON_IP
#   export COLONYPICK_SECURE_DIR="$PWD/lab-secure"
#   docker compose -f compose.yaml -f compose.secure.yaml --profile sim up
#   docker compose -f compose.yaml -f compose.secure.yaml run --rm operator   # colonypick status
#
# Each container gets only what its identity needs, read-only, at the same absolute path as in
# the folder (the paths its .json5 names): certs/ca.pem, its own certificate and key, its own
# <identity>.json5. No container gets ca-key.pem or another identity's key. The keys are 0600, so
# the files must belong to uid 1000 (the image's `colonypick` user). The router's certificate
# names `router`, the host the services dial here. The identities are of the station of
# `secure init --station` (default local): COLONYPICK_STATION must name the same one.
# `operator` (profile "operator", run on demand) is the operator's identity for the CLI:
#   docker compose -f compose.yaml -f compose.secure.yaml run --rm operator colonypick run \
#       --connect tls/router:7447 --zenoh-config "$COLONYPICK_SECURE_DIR/operator.json5"
# docs/deployment.md, Security.
x-ca: &ca ${COLONYPICK_SECURE_DIR:?set COLONYPICK_SECURE_DIR to the absolute path of colonypick secure init --dir}/certs/ca.pem:${COLONYPICK_SECURE_DIR}/certs/ca.pem:ro

services:
  router:
    command: ["colonypick", "router", "--zenoh-config", "${COLONYPICK_SECURE_DIR}/router.json5"]
    volumes:
      - *ca
      - ${COLONYPICK_SECURE_DIR}/certs/router.pem:${COLONYPICK_SECURE_DIR}/certs/router.pem:ro
      - ${COLONYPICK_SECURE_DIR}/certs/router-key.pem:${COLONYPICK_SECURE_DIR}/certs/router-key.pem:ro
      - ${COLONYPICK_SECURE_DIR}/router.json5:${COLONYPICK_SECURE_DIR}/router.json5:ro

  camera:
    command: ["colonypick", "serve", "camera", "--connect", "tls/router:7447",
              "--zenoh-config", "${COLONYPICK_SECURE_DIR}/camera.json5"]
    volumes:
      - *ca
      - ${COLONYPICK_SECURE_DIR}/certs/camera.pem:${COLONYPICK_SECURE_DIR}/certs/camera.pem:ro
      - ${COLONYPICK_SECURE_DIR}/certs/camera-key.pem:${COLONYPICK_SECURE_DIR}/certs/camera-key.pem:ro
      - ${COLONYPICK_SECURE_DIR}/camera.json5:${COLONYPICK_SECURE_DIR}/camera.json5:ro

  arm:
    command: ["colonypick", "serve", "arm", "--connect", "tls/router:7447",
              "--zenoh-config", "${COLONYPICK_SECURE_DIR}/arm.json5"]
    volumes:
      - *ca
      - ${COLONYPICK_SECURE_DIR}/certs/arm.pem:${COLONYPICK_SECURE_DIR}/certs/arm.pem:ro
      - ${COLONYPICK_SECURE_DIR}/certs/arm-key.pem:${COLONYPICK_SECURE_DIR}/certs/arm-key.pem:ro
      - ${COLONYPICK_SECURE_DIR}/arm.json5:${COLONYPICK_SECURE_DIR}/arm.json5:ro

  camera-sim:
    command: ["colonypick", "serve", "camera", "--sim", "--connect", "tls/router:7447",
              "--zenoh-config", "${COLONYPICK_SECURE_DIR}/camera.json5"]
    volumes:
      - *ca
      - ${COLONYPICK_SECURE_DIR}/certs/camera.pem:${COLONYPICK_SECURE_DIR}/certs/camera.pem:ro
      - ${COLONYPICK_SECURE_DIR}/certs/camera-key.pem:${COLONYPICK_SECURE_DIR}/certs/camera-key.pem:ro
      - ${COLONYPICK_SECURE_DIR}/camera.json5:${COLONYPICK_SECURE_DIR}/camera.json5:ro

  arm-sim:
    command: ["colonypick", "serve", "arm", "--sim", "--connect", "tls/router:7447",
              "--zenoh-config", "${COLONYPICK_SECURE_DIR}/arm.json5"]
    volumes:
      - *ca
      - ${COLONYPICK_SECURE_DIR}/certs/arm.pem:${COLONYPICK_SECURE_DIR}/certs/arm.pem:ro
      - ${COLONYPICK_SECURE_DIR}/certs/arm-key.pem:${COLONYPICK_SECURE_DIR}/certs/arm-key.pem:ro
      - ${COLONYPICK_SECURE_DIR}/arm.json5:${COLONYPICK_SECURE_DIR}/arm.json5:ro

  vision:
    command: ["colonypick", "serve", "vision", "--connect", "tls/router:7447",
              "--zenoh-config", "${COLONYPICK_SECURE_DIR}/vision.json5"]
    volumes:
      - *ca
      - ${COLONYPICK_SECURE_DIR}/certs/vision.pem:${COLONYPICK_SECURE_DIR}/certs/vision.pem:ro
      - ${COLONYPICK_SECURE_DIR}/certs/vision-key.pem:${COLONYPICK_SECURE_DIR}/certs/vision-key.pem:ro
      - ${COLONYPICK_SECURE_DIR}/vision.json5:${COLONYPICK_SECURE_DIR}/vision.json5:ro

  ik:
    command: ["colonypick", "serve", "ik", "--connect", "tls/router:7447",
              "--zenoh-config", "${COLONYPICK_SECURE_DIR}/ik.json5"]
    volumes:
      - *ca
      - ${COLONYPICK_SECURE_DIR}/certs/ik.pem:${COLONYPICK_SECURE_DIR}/certs/ik.pem:ro
      - ${COLONYPICK_SECURE_DIR}/certs/ik-key.pem:${COLONYPICK_SECURE_DIR}/certs/ik-key.pem:ro
      - ${COLONYPICK_SECURE_DIR}/ik.json5:${COLONYPICK_SECURE_DIR}/ik.json5:ro

  orchestrator:
    command: ["colonypick", "serve", "orchestrator", "--connect", "tls/router:7447",
              "--zenoh-config", "${COLONYPICK_SECURE_DIR}/orchestrator.json5"]
    volumes:
      - *ca
      - ${COLONYPICK_SECURE_DIR}/certs/orchestrator.pem:${COLONYPICK_SECURE_DIR}/certs/orchestrator.pem:ro
      - ${COLONYPICK_SECURE_DIR}/certs/orchestrator-key.pem:${COLONYPICK_SECURE_DIR}/certs/orchestrator-key.pem:ro
      - ${COLONYPICK_SECURE_DIR}/orchestrator.json5:${COLONYPICK_SECURE_DIR}/orchestrator.json5:ro

  operator:
    # the operator's identity for the CLI, on demand: `run --rm operator [colonypick ...]`
    image: ${COLONYPICK_IMAGE:-colonypick:latest}
    profiles: ["operator"]
    init: true
    ipc: private
    depends_on:
      router:
        condition: service_started
    environment:
      COLONYPICK_BUS__STATION: ${COLONYPICK_STATION:-local}
      COLONYPICK_BUS__SHARED_MEMORY: "false"
      COLONYPICK_BUS__MULTICAST_SCOUTING: "false"
    command: ["colonypick", "status", "--connect", "tls/router:7447",
              "--zenoh-config", "${COLONYPICK_SECURE_DIR}/operator.json5"]
    volumes:
      - *ca
      - ${COLONYPICK_SECURE_DIR}/certs/operator.pem:${COLONYPICK_SECURE_DIR}/certs/operator.pem:ro
      - ${COLONYPICK_SECURE_DIR}/certs/operator-key.pem:${COLONYPICK_SECURE_DIR}/certs/operator-key.pem:ro
      - ${COLONYPICK_SECURE_DIR}/operator.json5:${COLONYPICK_SECURE_DIR}/operator.json5:ro
