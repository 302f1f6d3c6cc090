# The whole rc-hil loop, one service per container, all from the project's Dockerfile, connected through
# the eclipse/zenoh router at tcp/router:7447 (every service a Zenoh client, so the router sees all traffic).
#
#   docker compose up                          # emulated bench (profile "emulated", set in .env)
#   COMPOSE_PROFILES=real-drive LINMOT_DRIVE_ADDRESS=192.168.1.10 LINMOT_DRIVE_B_ADDRESS=192.168.1.11 \
#     docker compose up                        # real LinMot drives A and B over LinUDP (two bridges)
#   RC_HIL_CONTROLLER_LAW=position-stream RC_HIL_DRIVE_CONTROL=position-stream docker compose up
#                                              # position-stream: drive A's own position loop closes it
#                                              # (works with either profile; drive B stays in current mode)
#   docker compose -f docker-compose.yml -f deploy/security/docker-compose.security.yml up  # auth + ACL
#
# Live view: the monitor serves the Rerun web viewer on http://localhost:9090 (gRPC stream on 9876);
# recordings and summary.json land in the "runs" volume (/runs/compose inside the monitor).
#
# No open door by default: the router (unauthenticated unless the security override is used) and the viewer
# are published on 127.0.0.1 only; RC_HIL_PUBLISH_ADDRESS=0.0.0.0 publishes them on every interface. The
# real-drive bridges refuse to serve a drive over the unauthenticated router: use the security override,
# or opt out with RC_HIL_ALLOW_INSECURE=1 (each bridge logs a warning at every start).
name: rc-hil

x-rc-hil: &rc-hil
  build: .
  image: rc-hil:0.1.0
  init: true
  depends_on:
    - router
  environment: &rc-hil-env
    RC_HIL_CONNECT: tcp/router:7447
    RC_HIL_ZENOH_MODE: client
    RC_HIL_ALLOW_INSECURE: ${RC_HIL_ALLOW_INSECURE:-}
    # A service ends 2 s after its router went (the controller quick-stops; a bridge's command timeout
    # already drives its axis safe): none runs on headless outside the deployment it belongs to.
    RC_HIL_ROUTER_LOSS_STOP_S: ${RC_HIL_ROUTER_LOSS_STOP_S:-2}
  stop_grace_period: 5s
  # --rt-priority auto: SCHED_FIFO needs CAP_SYS_NICE in the container (else a warning, normal priority).
  cap_add: ["SYS_NICE"]

services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["--listen", "tcp/[::]:7447", "--no-multicast-scouting"]
    ports:
      - "${RC_HIL_PUBLISH_ADDRESS:-127.0.0.1}:7447:7447"

  emulator:
    <<: *rc-hil
    profiles: ["emulated"]
    command: ["emulator", "--rt-priority", "auto", "--mode", "realtime", "--ts", "0.0005",
              "--command-mode", "${RC_HIL_DRIVE_CONTROL:-current}"]

  bridge-a:
    <<: *rc-hil
    profiles: ["real-drive"]
    command: ["bridge", "linudp", "--rt-priority", "auto", "--axis", "A",
              "--drive-address", "${LINMOT_DRIVE_ADDRESS:-192.168.1.10}",
              "--ts-us", "500", "--command-mode", "${RC_HIL_DRIVE_CONTROL:-current}"]

  bridge-b:
    <<: *rc-hil
    profiles: ["real-drive"]
    command: ["bridge", "linudp", "--rt-priority", "auto", "--axis", "B",
              "--drive-address", "${LINMOT_DRIVE_B_ADDRESS:-192.168.1.11}",
              "--ts-us", "500", "--command-mode", "current"]

  disturbance:
    <<: *rc-hil
    command: ["disturbance", "--rt-priority", "auto", "--load", "spring_damper", "--stiffness", "500",
              "--damping", "100"]

  controller:
    <<: *rc-hil
    command: ["controller", "--rt-priority", "auto", "--mode", "realtime",
              "--law", "${RC_HIL_CONTROLLER_LAW:-cascade}"]

  trajectory:
    <<: *rc-hil
    command: ["trajectory", "--rt-priority", "auto", "--degree", "3", "--knot-span", "0.25", "--ts", "0.0005",
              "--gain", "1.0", "--rc-start", "15"]

  monitor:
    <<: *rc-hil
    command: ["monitor", "--rt-priority", "auto", "--out", "/runs/compose", "--viewer", "web",
              "--web-port", "9090", "--web-host", "0.0.0.0",
              "--grpc-port", "9876", "--ts", "0.0005"]
    ports:
      - "${RC_HIL_PUBLISH_ADDRESS:-127.0.0.1}:9090:9090"
      - "${RC_HIL_PUBLISH_ADDRESS:-127.0.0.1}:9876:9876"
    volumes:
      - runs:/runs

volumes:
  runs:
