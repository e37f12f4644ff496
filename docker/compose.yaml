# The fleet on one Docker host: PostgreSQL (migrated once), a Zenoh router, the fleet server with several
# workers, the quick library published and activated, and three simulated vehicles each driven by its
# client through the router. From the repository root:
#   docker compose -f docker/compose.yaml up --build
# Add a vehicle by copying a vehicle-N / client-N pair with a new id. Set POSTGRES_PASSWORD (e.g. in a
# .env beside this file) for anything but a local trial. GPU training: docker/compose.gpu.yaml.

x-server: &server-image
  build:
    context: ..
    dockerfile: docker/Dockerfile
    target: server
  environment: &registry-env
    VERTIAKD_REGISTRY_URL: postgresql+psycopg://vertiakd:${POSTGRES_PASSWORD:-vertiakd}@postgres:5432/vertiakd
    VERTIAKD_ARTIFACT_DIR: /data/registry/artifacts

x-vehicle: &vehicle
  build:
    context: ..
    dockerfile: docker/Dockerfile
    target: sim
  depends_on:
    zenoh:
      condition: service_started
  restart: "no"

x-client: &client
  build:
    context: ..
    dockerfile: docker/Dockerfile
    target: client
  environment:
    VERTIAKD_API_KEY_FILE: /secrets/vehicle.key
    VERTIAKD_SERVER_URL: http://server:8000
  volumes:
    - secrets:/secrets:ro
    - drives:/data
  restart: "no"

services:
  postgres:
    image: postgres:16.4-alpine
    environment:
      POSTGRES_USER: vertiakd
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-vertiakd}
      POSTGRES_DB: vertiakd
    volumes:
      - postgres:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "vertiakd", "-d", "vertiakd"]
      interval: 5s
      timeout: 3s
      retries: 20

  migrate:
    <<: *server-image
    command: ["registry", "migrate"]
    depends_on:
      postgres:
        condition: service_healthy

  keys-admin:
    <<: *server-image
    command: ["keys", "create", "--name", "compose-admin", "--scope", "admin", "--out", "/secrets/admin.key", "--if-absent"]
    volumes:
      - secrets:/secrets
    depends_on:
      migrate:
        condition: service_completed_successfully

  keys-vehicle:
    <<: *server-image
    command: ["keys", "create", "--name", "compose-vehicles", "--scope", "vehicle", "--out", "/secrets/vehicle.key", "--if-absent"]
    volumes:
      - secrets:/secrets
    depends_on:
      keys-admin:
        condition: service_completed_successfully

  # The official router image, at the version of the eclipse-zenoh package the images carry.
  zenoh:
    image: eclipse/zenoh:1.10.2
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]

  server:
    <<: *server-image
    command: ["serve", "--host", "0.0.0.0", "--port", "8000", "--workers", "4"]
    environment:
      <<: *registry-env
      VERTIAKD_ACTIVE_CHECK_S: "2.0"
    volumes:
      - artifacts:/data/registry/artifacts
    ports:
      - "127.0.0.1:8000:8000"
    # Live, for the order of start-up: /readyz (the image's health check) answers 503 until `publish`
    # below has activated a library.
    healthcheck:
      test: ["CMD", "python", "-c", "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=3).status != 200)"]
      interval: 5s
      timeout: 3s
      retries: 30
    depends_on:
      migrate:
        condition: service_completed_successfully

  publish:
    <<: *server-image
    command: ["publish", "/bundles/quick", "--activate", "--server", "http://server:8000"]
    environment:
      VERTIAKD_API_KEY_FILE: /secrets/admin.key
    volumes:
      - secrets:/secrets:ro
    depends_on:
      server:
        condition: service_healthy
      keys-admin:
        condition: service_completed_successfully

  vehicle-1:
    <<: *vehicle
    command: ["sim", "--vehicle", "1.2,0.65,1.0", "--world", "7:mid", "--id", "vehicle-1", "--connect", "tcp/zenoh:7447"]
  vehicle-2:
    <<: *vehicle
    command: ["sim", "--vehicle", "0.8,0.9,1.3", "--world", "8:high", "--id", "vehicle-2", "--connect", "tcp/zenoh:7447"]
  vehicle-3:
    <<: *vehicle
    command: ["sim", "--vehicle", "1.7,0.7,0.8", "--world", "9:low", "--id", "vehicle-3", "--connect", "tcp/zenoh:7447"]

  client-1:
    <<: *client
    command: ["drive", "--vehicle-id", "vehicle-1", "--config", "1.2,0.65,1.0", "--path", "s-curve", "--zenoh", "tcp/zenoh:7447", "--bundle", "/bundles/quick", "--out", "/data/vehicle-1", "--cache", "/data/cache-1"]
    depends_on: &client-after
      publish:
        condition: service_completed_successfully
      keys-vehicle:
        condition: service_completed_successfully
  client-2:
    <<: *client
    command: ["drive", "--vehicle-id", "vehicle-2", "--config", "0.8,0.9,1.3", "--path", "s-curve", "--zenoh", "tcp/zenoh:7447", "--bundle", "/bundles/quick", "--out", "/data/vehicle-2", "--cache", "/data/cache-2"]
    depends_on: *client-after
  client-3:
    <<: *client
    command: ["drive", "--vehicle-id", "vehicle-3", "--config", "1.7,0.7,0.8", "--path", "s-curve", "--zenoh", "tcp/zenoh:7447", "--bundle", "/bundles/quick", "--out", "/data/vehicle-3", "--cache", "/data/cache-3"]
    depends_on: *client-after

  # Collection and training of a library (not started by `up`; `docker compose run trainer`).
  trainer:
    build:
      context: ..
      dockerfile: docker/Dockerfile
      target: trainer
    profiles: ["train"]
    command: ["train", "--preset", "quick", "--data", "/data/train/data", "--out", "/data/train"]
    volumes:
      - training:/data

volumes:
  postgres:
  secrets:
  artifacts:
  drives:
  training:
