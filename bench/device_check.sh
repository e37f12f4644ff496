#!/usr/bin/env bash
# The accelerator check of the deployment work, ready for a machine with a CUDA GPU (none is lent to
# this project's sessions so far). From the repository root, with a Python whose torch sees the GPU and
# the project importable (pip install -e '.[sim,server,client]', or wheels carried onto the machine):
#   OUT=/some/folder bash bench/device_check.sh
# It writes, under $OUT: train_device.json (the paper preset's training steps per second of each
# trainer, on the CPU and on the GPU, synthetic inputs: bench/train_device.py), nvidia-smi.txt (the card),
# and the log. MPPI and the server's prior still run on the CPU (their --device is not built yet), so
# their benchmarks are not part of this check.
set -euo pipefail
out="${OUT:?set OUT to the folder for the results}"
mkdir -p "$out"
export PYTHONUNBUFFERED=1
nvidia-smi > "$out/nvidia-smi.txt" 2>&1 || echo "no nvidia-smi" > "$out/nvidia-smi.txt"
python3 -c "import torch; assert torch.cuda.is_available(), 'torch sees no CUDA device'; print(torch.__version__, torch.cuda.get_device_name(0))" | tee "$out/log"
VERTIAKD_BENCH_PRESET="${VERTIAKD_BENCH_PRESET:-paper}" python3 -m bench train_device 2>&1 | tee -a "$out/log"
cp bench/results/train_device.json "$out/"
