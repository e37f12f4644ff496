# The project on CPU torch; runs the `vertiakd` command (e.g. `docker run IMAGE collect --help`).
# Build from the repository root: docker build -f docker/Dockerfile -t vertiakd .
FROM python:3.11-slim

ENV PIP_NO_CACHE_DIR=1 PYTHONUNBUFFERED=1
# MuJoCo renders nothing here, but its wheel links against these GL/X libraries.
RUN apt-get update \
    && apt-get install -y --no-install-recommends libgl1 libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /app
# CPU wheels of torch; the default index would pull a multi-GB CUDA build.
RUN pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu
COPY pyproject.toml README.md ./
COPY vertiakd vertiakd
COPY sim sim
COPY server server
COPY client client
COPY fleet_registry fleet_registry
RUN pip install '.[sim,server,client]'

ENTRYPOINT ["vertiakd"]
CMD ["--help"]
