# Secure deployment override (docs/security.md): user/password authentication + access control on the
# router, every service a Zenoh *client* with its own identity. Generate the secrets first (not in git):
#
#   rc-hil security init --out deploy/security/local --listen "tcp/[::]:7447" \
#       --mount-dir /etc/rc-hil/security
#   chown 1000 deploy/security/local/*.credentials.toml   # the rc-hil image runs as uid 1000
#
# then: docker compose -f docker-compose.yml -f deploy/security/docker-compose.security.yml up
# Service names must match the top-level docker-compose.yml and are the Zenoh identities (the drive
# bridges bridge-a and bridge-b too: their health keys carry those names). Each service mounts only its
# own file.

x-secure-client: &secure-client
  RC_HIL_ZENOH_MODE: client          # peers would bypass the router's ACL (docs/security.md)
  RC_HIL_CONNECT: tcp/router:7447

services:
  router:
    volumes:
      - ./deploy/security/local/router.json5:/etc/rc-hil/security/router.json5:ro
      - ./deploy/security/local/credentials.txt:/etc/rc-hil/security/credentials.txt:ro
    command: ["-c", "/etc/rc-hil/security/router.json5"]

  emulator:
    environment:
      <<: *secure-client
      RC_HIL_ZENOH_CREDENTIALS: /etc/rc-hil/security/emulator.credentials.toml
    volumes:
      - ./deploy/security/local/emulator.credentials.toml:/etc/rc-hil/security/emulator.credentials.toml:ro

  bridge-a:
    environment:
      <<: *secure-client
      RC_HIL_ZENOH_CREDENTIALS: /etc/rc-hil/security/bridge-a.credentials.toml
    volumes:
      - ./deploy/security/local/bridge-a.credentials.toml:/etc/rc-hil/security/bridge-a.credentials.toml:ro

  bridge-b:
    environment:
      <<: *secure-client
      RC_HIL_ZENOH_CREDENTIALS: /etc/rc-hil/security/bridge-b.credentials.toml
    volumes:
      - ./deploy/security/local/bridge-b.credentials.toml:/etc/rc-hil/security/bridge-b.credentials.toml:ro

  controller:
    environment:
      <<: *secure-client
      RC_HIL_ZENOH_CREDENTIALS: /etc/rc-hil/security/controller.credentials.toml
    volumes:
      - ./deploy/security/local/controller.credentials.toml:/etc/rc-hil/security/controller.credentials.toml:ro

  disturbance:
    environment:
      <<: *secure-client
      RC_HIL_ZENOH_CREDENTIALS: /etc/rc-hil/security/disturbance.credentials.toml
    volumes:
      - ./deploy/security/local/disturbance.credentials.toml:/etc/rc-hil/security/disturbance.credentials.toml:ro

  trajectory:
    environment:
      <<: *secure-client
      RC_HIL_ZENOH_CREDENTIALS: /etc/rc-hil/security/trajectory.credentials.toml
    volumes:
      - ./deploy/security/local/trajectory.credentials.toml:/etc/rc-hil/security/trajectory.credentials.toml:ro

  monitor:
    environment:
      <<: *secure-client
      RC_HIL_ZENOH_CREDENTIALS: /etc/rc-hil/security/monitor.credentials.toml
    volumes:
      - ./deploy/security/local/monitor.credentials.toml:/etc/rc-hil/security/monitor.credentials.toml:ro
