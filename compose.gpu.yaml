# Vision on an NVIDIA GPU: an override of compose.yaml, for a machine with the NVIDIA container
# toolkit (the image's torch must be a CUDA build: docker compose build --build-arg TORCH_INDEX=).
#   docker compose -f compose.yaml -f compose.gpu.yaml --profile hardware up
# Without this file every profile, sim included, runs on a laptop with no NVIDIA toolkit.
services:
  vision:
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
