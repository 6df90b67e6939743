# Opens this host's router to actors on other hosts, with mutual TLS:
#
#   segdoom certs --out deploy/certs --hosts router,THIS_HOST   # once
#   docker compose -f docker-compose.yml -f deploy/tls.compose.yml up
#
# The router listens on tls/0.0.0.0:7448, published on the host's port
# 7448; deploy/actors.compose.yml runs actors elsewhere against it
# (SEGDOOM_ROUTER=tls/THIS_HOST:7448). `router` must be among --hosts: this
# host's own roles reach the router by that name. segdoom's --tls takes
# only tls/ endpoints (plain TCP would bypass the certificates), so with
# this file every role of the cluster, here too, shows its certificate, and
# the router's access control applies to all of them. Keep ca.key off the
# cluster once the certificates are made (nothing here reads it).

x-tls: &tls
  SEGDOOM_TLS: /segdoom/certs
  SEGDOOM_ROUTER: tls/router:7448

services:
  router:
    environment:
      <<: *tls
      SEGDOOM_LISTEN: tls/0.0.0.0:7448
    ports:
      - "7448:7448"
    volumes:
      - .:/segdoom/project:ro
      - ./deploy/certs:/segdoom/certs:ro
  learner:
    environment: *tls
    volumes:
      - .:/segdoom/project:ro
      - ./deploy/certs:/segdoom/certs:ro
      - runs:/segdoom/runs
  actor:
    environment: *tls
    volumes:
      - .:/segdoom/project:ro
      - ./deploy/certs:/segdoom/certs:ro
  segmenter:
    environment: *tls
    volumes:
      - .:/segdoom/project:ro
      - ./deploy/certs:/segdoom/certs:ro
      - ${SEGDOOM_MODEL_DIR:-./deploy/model}:/segdoom/model:ro
  recorder:
    environment: *tls
    volumes:
      - .:/segdoom/project:ro
      - ./deploy/certs:/segdoom/certs:ro
      - recordings:/segdoom/recordings
  status:
    environment: *tls
    volumes:
      - .:/segdoom/project:ro
      - ./deploy/certs:/segdoom/certs:ro
      - runs:/segdoom/runs
      - recordings:/segdoom/recordings
