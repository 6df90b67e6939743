# A segdoom training cluster on one host: a router, the learner and two
# actors (more with --scale actor=N), plus a segmentation service and an
# episode recorder under profiles. Every service is the one image that
# deploy/build-image builds; its entrypoint (deploy/segdoom-role) adds the
# flags they share.
#
#   deploy/build-image
#   docker compose up                         # trains deploy/run.toml (the quick preset)
#   SEGDOOM_RUN_CONFIG=cartpole docker compose up
#   docker compose up --scale actor=4
#   docker compose logs -f learner            # progress lines
#   docker compose run --rm status            # live roles and their stats
#   docker compose down                       # the checkpoint stays on the runs volume
#   docker compose --profile record up        # also record episodes (recordings volume)
#
# Within the Compose specification: Compose v2 (`docker compose`) and
# Debian's Compose v1.29 (`docker-compose`) both read it. Inside this
# network the roles talk plain TCP to the router; deploy/tls.compose.yml
# opens it to other hosts with mutual TLS, deploy/actors.compose.yml runs
# actors there, deploy/gpu.compose.yml puts the learner on a GPU.

x-segdoom: &segdoom
  image: ${SEGDOOM_IMAGE:-segdoom:latest}
  # No container_name anywhere: it would stop --scale.
  restart: unless-stopped
  environment: &env
    # A preset name (cartpole, quick, thesis-ss, ...) or a TOML file,
    # relative to this directory.
    SEGDOOM_RUN_CONFIG: ${SEGDOOM_RUN_CONFIG:-deploy/run.toml}
    SEGDOOM_RUN: ${SEGDOOM_RUN:-cluster}
    # text (no colour codes without a terminal) or json, for log collectors.
    SEGDOOM_LOG_FORMAT: ${SEGDOOM_LOG_FORMAT:-text}
  volumes:
    # The run configs; read-only, the roles work in /segdoom/work.
    - .:/segdoom/project:ro
  # Time for a clean stop: the learner writes its checkpoint on SIGTERM,
  # actors close their engines.
  stop_grace_period: 60s

x-health: &health
  # Each check starts a `segdoom status` (about 0.5 s of CPU): often enough
  # to start a cluster quickly (SEGDOOM_HEALTH_INTERVAL=3s does in tests),
  # rarely enough to cost training nothing.
  interval: ${SEGDOOM_HEALTH_INTERVAL:-30s}
  timeout: 20s
  retries: 3

services:
  router:
    <<: *segdoom
    command: [router]
    healthcheck:
      <<: *health
      test: [CMD, segdoom-role, health, router]

  learner:
    <<: *segdoom
    # The entrypoint adds --resume when the runs volume holds a checkpoint,
    # so a restarted container (or `down` then `up`) continues the run.
    command: [learner]
    volumes:
      - .:/segdoom/project:ro
      - runs:/segdoom/runs
    depends_on:
      router:
        condition: service_healthy
    healthcheck:
      <<: *health
      test: [CMD, segdoom-role, health, learner]

  actor:
    <<: *segdoom
    command: [actor]
    # Ids are the container's host name and a random suffix: replicas never
    # share one, and their seeds derive from it.
    deploy:
      replicas: 2
    depends_on:
      router:
        condition: service_healthy
    healthcheck:
      <<: *health
      test: [CMD, segdoom-role, health, actor]

  segmenter:
    <<: *segdoom
    profiles: [segmenter]
    # Masks for actors whose run config says ss_source = "model". The model
    # is a `segdoom segmenter train` output directory on the host.
    command: [segmenter]
    volumes:
      - .:/segdoom/project:ro
      - ${SEGDOOM_MODEL_DIR:-./deploy/model}:/segdoom/model:ro
    depends_on:
      router:
        condition: service_healthy
    healthcheck:
      <<: *health
      test: [CMD, segdoom-role, health, segmenter]

  recorder:
    <<: *segdoom
    profiles: [record]
    # MCAP episode logs on the recordings volume: `docker compose run --rm
    # status segdoom replay stats /segdoom/recordings/*.mcap` reads them.
    command: [recorder]
    volumes:
      - .:/segdoom/project:ro
      - recordings:/segdoom/recordings
    depends_on:
      router:
        condition: service_healthy
    healthcheck:
      <<: *health
      test: [CMD, segdoom-role, health, recorder]

  # `docker compose run --rm status` (or `... status --json`): the run's
  # live roles. Not a long-running service, so it starts only when run.
  status:
    <<: *segdoom
    profiles: [tools]
    restart: "no"
    command: [status]
    volumes:
      - .:/segdoom/project:ro
      - runs:/segdoom/runs
      - recordings:/segdoom/recordings

volumes:
  runs:
  recordings:
