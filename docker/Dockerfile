# The project's images, one target each, from one base (build from the repository root):
#   docker build -f docker/Dockerfile --target server  -t vertiakd-server  .   # fleet server (+ the quick bundle)
#   docker build -f docker/Dockerfile --target sim     -t vertiakd-sim     .   # a simulated vehicle
#   docker build -f docker/Dockerfile --target client  -t vertiakd-client  .   # the vehicle client
#   docker build -f docker/Dockerfile --target trainer -t vertiakd-trainer .   # collection and training
# CPU torch by default. GPU variant (trainer, or a client that runs MPPI on a GPU): pass a CUDA wheel index,
#   --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu128
# and run with the NVIDIA container toolkit (`docker run --gpus all`, or docker/compose.gpu.yaml).
# Every other dependency is pinned in docker/requirements.txt (`python docker/lock.py` regenerates it).

FROM python:3.11-slim AS base
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PYTHONUNBUFFERED=1 PYTHONDONTWRITEBYTECODE=1
# MuJoCo renders nothing here, but its wheel links against these GL/X libraries.
RUN apt-get update \
    && apt-get install -y --no-install-recommends libgl1 libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/*
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
ARG TORCH_VERSION=2.13.0
RUN pip install "torch==${TORCH_VERSION}" --index-url "${TORCH_INDEX}"
COPY docker/requirements.txt /tmp/requirements.txt
RUN pip install -r /tmp/requirements.txt
WORKDIR /app
COPY pyproject.toml README.md ./
COPY vertiakd vertiakd
COPY sim sim
COPY server server
COPY client client
COPY fleet_registry fleet_registry
# Dependencies are already pinned above: install the project alone.
RUN pip install --no-deps .
# A new named volume mounted on /data or /secrets starts as these folders are: owned by this user.
RUN useradd --create-home --uid 10001 vertiakd \
    && mkdir -p /data /secrets && chown vertiakd /data /secrets
USER vertiakd
ENTRYPOINT ["vertiakd"]
CMD ["--help"]

FROM base AS server
# The committed quick library, for the publish step; mount another at /bundles to serve it instead.
COPY --chown=vertiakd bundles/quick /bundles/quick
ENV VERTIAKD_HOST=0.0.0.0 VERTIAKD_PORT=8000 \
    VERTIAKD_REGISTRY_URL=sqlite:////data/registry/registry.db VERTIAKD_ARTIFACT_DIR=/data/registry/artifacts
EXPOSE 8000
# Ready: a library is active and the registry answers (503 before the first publish).
HEALTHCHECK --interval=10s --timeout=3s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=3).status != 200)"]
CMD ["serve"]

FROM base AS sim
EXPOSE 7447
CMD ["sim", "--help"]

FROM base AS client
# The client falls back on a library of its own when the server cannot be reached.
COPY --chown=vertiakd bundles/quick /bundles/quick
CMD ["drive", "--help"]

FROM base AS trainer
CMD ["train", "--help"]
