# The segdoom image: one image, every role (router, learner, actor,
# segmenter, recorder, status) a different command. Build it with
# `deploy/build-image` (one command), which stages the build context this
# file expects:
#
#   segdoom      the release binary
#   maps/        the thesis maps (../shared/maps/segdoom: reference data
#                beside the project, never committed)
#   segdoom-role the entrypoint (deploy/segdoom-role)
#
# and first builds RUNTIME_IMAGE from deploy/runtime.Dockerfile on
# BASE_IMAGE (a public Debian bookworm image where one can pull, else a
# local one from debootstrap + docker import): Debian's python3.11 and the
# virtualenv the binary was built against (torch 2.15.0 with its CUDA
# libraries, vizdoom, gymnasium, ... from python/requirements.txt).
#
# Why the virtualenv is copied rather than the binary built in a builder
# stage: the binary bakes in absolute paths at build time (rpaths to the
# virtualenv's torch/lib and libpython's directory, the virtualenv's
# site-packages for the embedded interpreter). deploy/build-image reads them
# from the binary and the runtime puts the same files at the same absolute
# paths, so the binary runs in a container exactly as on the host, with no
# LD_LIBRARY_PATH or activated virtualenv, and an image costs a copy
# instead of a 20-minute compile with torch downloaded again. Nothing is
# downloaded when a container starts.
#
# No `# syntax=` line, and the classic builder (DOCKER_BUILDKIT=0): BuildKit
# asks a registry for metadata even for local images, and machines without
# a registry must build too.

# deploy/build-image names it: segdoom-runtime:<hash of its inputs>.
ARG RUNTIME_IMAGE=segdoom-runtime:latest
FROM ${RUNTIME_IMAGE}

# Least often changed first: a rebuild after a code change adds only the
# binary's layer.
COPY maps/ /opt/segdoom/maps/
COPY segdoom-role /usr/local/bin/segdoom-role
COPY segdoom /usr/local/bin/segdoom

# The binary's default is ../shared/maps beside the checkout it was built
# in, which does not exist here. Run directories, recordings and the
# segmenter's model are volumes (see docker-compose.yml); the project
# directory is mounted at the working directory for the run configs.
ENV SEGDOOM_MAPS=/opt/segdoom/maps
WORKDIR /segdoom/project
# Checked at build time: the binary finds libtorch and libpython in the
# image (a missing library fails the build here instead of every container
# at start).
RUN segdoom --version
ENTRYPOINT ["segdoom-role"]
CMD ["segdoom", "--help"]
