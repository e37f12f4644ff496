# GPU variant of the trainer (the NVIDIA container toolkit on the host), over docker/compose.yaml:
#   docker compose -f docker/compose.yaml -f docker/compose.gpu.yaml run trainer
services:
  trainer:
    build:
      args:
        TORCH_INDEX: https://download.pytorch.org/whl/cu128
    command: ["train", "--preset", "paper", "--device", "cuda", "--data", "/data/train/data", "--out", "/data/train"]
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
