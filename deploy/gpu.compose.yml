# The learner (and the segmenter, under its profile) on a GPU:
#
#   docker compose -f docker-compose.yml -f deploy/gpu.compose.yml up
#
# Reserves one GPU for each through the NVIDIA container runtime (install
# nvidia-container-toolkit on the host; the image's torch brings its CUDA
# libraries) and trains deploy/run-gpu.toml, the quick preset with the
# learner's `device = "cuda"`, unless SEGDOOM_RUN_CONFIG names another run
# config (set `device` in its [learner] then). Actors stay on the CPU.
# No GPU is needed to check the file:
#
#   docker-compose -f docker-compose.yml -f deploy/gpu.compose.yml config

services:
  learner:
    environment:
      SEGDOOM_RUN_CONFIG: ${SEGDOOM_RUN_CONFIG:-deploy/run-gpu.toml}
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]

  segmenter:
    command: [segmenter, --device, cuda]
    environment:
      SEGDOOM_RUN_CONFIG: ${SEGDOOM_RUN_CONFIG:-deploy/run-gpu.toml}
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]

  # Every role reads the learner's run config: one run.
  actor:
    environment:
      SEGDOOM_RUN_CONFIG: ${SEGDOOM_RUN_CONFIG:-deploy/run-gpu.toml}
  recorder:
    environment:
      SEGDOOM_RUN_CONFIG: ${SEGDOOM_RUN_CONFIG:-deploy/run-gpu.toml}
