# The runtime layers under the segdoom image: Debian, the interpreter the
# virtualenv is based on, and the virtualenv (torch with its CUDA libraries:
# several GB). deploy/build-image builds this only when its inputs change
# (it tags it segdoom-runtime:<hash of them>), because the classic builder
# sends the whole context on every build: 6 GB of virtualenv took 1.5 min
# to send and 2.3 min to copy here, on every build of the binary's image,
# when the top-level Dockerfile's context is the binary and the maps.
#
# Context (staged by deploy/build-image):
#   venv/     the virtualenv the binary was built against, copied to the
#             absolute path the binary's rpath and site-packages name
#   python/   the base interpreter's prefix when it is not Debian's own
#             python3.11 (e.g. pyenv's), under its absolute path, and
#             etc/segdoom/runtime.txt (what was staged, for `docker run ...
#             cat`; it also keeps this layer from being empty, which the
#             classic builder cannot commit before another COPY)
#
# No `# syntax=` line, classic builder (DOCKER_BUILDKIT=0): BuildKit asks a
# registry for metadata even for local images.

# A public Debian bookworm image for users who can pull; deploy/build-image
# makes a local one with debootstrap + docker import when it is missing.
ARG BASE_IMAGE=debian:bookworm-slim
FROM ${BASE_IMAGE}

# Where the virtualenv lived on the build host, hence where the binary looks.
ARG SEGDOOM_VENV
# Debian's packages for the interpreter the virtualenv is based on (only
# ca-certificates when python/ brings its own); skipped when the base has
# them already, as deploy/build-image's debootstrap base does.
ARG APT_PACKAGES="python3.11 libpython3.11 ca-certificates"

RUN test -n "${SEGDOOM_VENV}" || { echo "build with deploy/build-image (it sets SEGDOOM_VENV)" >&2; exit 1; } \
    && if [ -n "${APT_PACKAGES}" ] && ! dpkg -s ${APT_PACKAGES} >/dev/null 2>&1; then \
        apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends ${APT_PACKAGES} \
        && rm -rf /var/lib/apt/lists/*; \
    fi
COPY python/ /
COPY venv/ ${SEGDOOM_VENV}/
