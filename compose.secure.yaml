# The stack behind mTLS and the deny-by-default access control of `colonypick secure init`: an
# override of compose.yaml. Make the folder once, then name it (an absolute path) for compose:
#
#   colonypick secure init --dir "$PWD/lab-secure" --host JETSON_IP
#   export COLONYPICK_SECURE_DIR="$PWD/lab-secure"
#   docker compose -f compose.yaml -f compose.secure.yaml --profile sim up
#   docker compose -f compose.yaml -f compose.secure.yaml run --rm orchestrator colonypick status \
#       --connect tls/router:7447 --zenoh-config "$COLONYPICK_SECURE_DIR/operator.json5"
#
# The folder is mounted read-only at the same path in every container, so the absolute paths
# written in its .json5 files hold there; its keys are 0600, so the files must belong to uid 1000
# (the image's `colonypick` user). The router's certificate names `router`, the host the services
# dial here; each service shows its own identity's certificate. docs/deployment.md, Security.
x-secure: &secure
  - ${COLONYPICK_SECURE_DIR:?set COLONYPICK_SECURE_DIR to the absolute path of colonypick secure init --dir}:${COLONYPICK_SECURE_DIR}:ro

services:
  router:
    command: ["colonypick", "router", "--zenoh-config", "${COLONYPICK_SECURE_DIR}/router.json5"]
    volumes: *secure

  camera:
    command: ["colonypick", "serve", "camera", "--connect", "tls/router:7447",
              "--zenoh-config", "${COLONYPICK_SECURE_DIR}/camera.json5"]
    volumes: *secure

  arm:
    command: ["colonypick", "serve", "arm", "--connect", "tls/router:7447",
              "--zenoh-config", "${COLONYPICK_SECURE_DIR}/arm.json5"]
    volumes: *secure

  camera-sim:
    command: ["colonypick", "serve", "camera", "--sim", "--connect", "tls/router:7447",
              "--zenoh-config", "${COLONYPICK_SECURE_DIR}/camera.json5"]
    volumes: *secure

  arm-sim:
    command: ["colonypick", "serve", "arm", "--sim", "--connect", "tls/router:7447",
              "--zenoh-config", "${COLONYPICK_SECURE_DIR}/arm.json5"]
    volumes: *secure

  vision:
    command: ["colonypick", "serve", "vision", "--connect", "tls/router:7447",
              "--zenoh-config", "${COLONYPICK_SECURE_DIR}/vision.json5"]
    volumes: *secure

  ik:
    command: ["colonypick", "serve", "ik", "--connect", "tls/router:7447",
              "--zenoh-config", "${COLONYPICK_SECURE_DIR}/ik.json5"]
    volumes: *secure

  orchestrator:
    command: ["colonypick", "serve", "orchestrator", "--connect", "tls/router:7447",
              "--zenoh-config", "${COLONYPICK_SECURE_DIR}/orchestrator.json5"]
    volumes: *secure
