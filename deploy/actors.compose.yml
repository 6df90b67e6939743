# Actors only, on a host other than the router's, joining its cluster over
# mutual TLS (the router's host runs docker-compose.yml with
# deploy/tls.compose.yml):
#
#   # copy deploy/certs/{ca.pem,actor.pem,actor.key} from the router's host
#   SEGDOOM_ROUTER=tls/ROUTER_HOST:7448 docker compose -f deploy/actors.compose.yml up --scale actor=4
#
# SEGDOOM_RUN_CONFIG and SEGDOOM_RUN must match the cluster's (defaults:
# deploy/run.toml and cluster). Build or load the same image here
# (deploy/build-image, or `docker save segdoom:latest | ssh HOST docker load`).

services:
  actor:
    image: ${SEGDOOM_IMAGE:-segdoom:latest}
    restart: unless-stopped
    command: [actor]
    environment:
      SEGDOOM_ROUTER: ${SEGDOOM_ROUTER:?set SEGDOOM_ROUTER to the cluster's router, e.g. SEGDOOM_ROUTER=tls/router.example:7448}
      SEGDOOM_TLS: /segdoom/certs
      SEGDOOM_RUN_CONFIG: ${SEGDOOM_RUN_CONFIG:-deploy/run.toml}
      SEGDOOM_RUN: ${SEGDOOM_RUN:-cluster}
      SEGDOOM_LOG_FORMAT: ${SEGDOOM_LOG_FORMAT:-text}
    volumes:
      # This file's directory is deploy/: the project is one up.
      - ..:/segdoom/project:ro
      # Only the actors' certificate and the CA's public one.
      - ../deploy/certs/ca.pem:/segdoom/certs/ca.pem:ro
      - ../deploy/certs/actor.pem:/segdoom/certs/actor.pem:ro
      - ../deploy/certs/actor.key:/segdoom/certs/actor.key:ro
    deploy:
      replicas: 2
    stop_grace_period: 60s
    healthcheck:
      test: [CMD, segdoom-role, health, actor]
      interval: ${SEGDOOM_HEALTH_INTERVAL:-30s}
      timeout: 20s
      retries: 3
