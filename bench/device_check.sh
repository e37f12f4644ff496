#!/usr/bin/env bash
# The accelerator check of the deployment work, ready for a machine with a CUDA GPU (none is lent to
# this project's sessions so far). From the repository root, with a Python whose torch sees the GPU and
# the project importable (pip install -e '.[sim,server,client]', or wheels carried onto the machine):
#   OUT=/some/folder bash bench/device_check.sh
# It writes, under $OUT: cuda_tests.txt (tests/core/test_cuda.py: the GPU's prior, MPPI plan and a
# navigation run against the CPU's), train_device.json (the paper preset's training steps per second of
# each trainer, on the CPU and on the GPU, synthetic inputs: bench/train_device.py), infer_device.json
# (one MPPI control step at K = 800, T = 20 and the server's prior, on both: bench/infer_device.py),
# nvidia-smi.txt (the card), and the log.
set -euo pipefail
out="${OUT:?set OUT to the folder for the results}"
mkdir -p "$out"
export PYTHONUNBUFFERED=1
nvidia-smi > "$out/nvidia-smi.txt" 2>&1 || echo "no nvidia-smi" > "$out/nvidia-smi.txt"
python3 -c "import torch; assert torch.cuda.is_available(), 'torch sees no CUDA device'; print(torch.__version__, torch.cuda.get_device_name(0))" | tee "$out/log"
python3 -m pytest -q -p no:cacheprovider tests/core/test_cuda.py 2>&1 | tee "$out/cuda_tests.txt"
VERTIAKD_BENCH_PRESET="${VERTIAKD_BENCH_PRESET:-paper}" python3 -m bench train_device infer_device 2>&1 | tee -a "$out/log"
cp bench/results/train_device.json bench/results/infer_device.json "$out/"
