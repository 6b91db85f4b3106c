# The service and a one-shot render client.
#
#   WAVETEX_TOKEN=... docker compose -f deploy/compose.yaml up -d server
#   DATASET=ID docker compose -f deploy/compose.yaml run --rm client
#
# (podman: `podman-compose` reads the same file.) Data lives in the named volume
# wavetex-data; see the README's deployment section for upgrades and backups.
name: wavetex

services:
  server:
    build:
      context: ..
      dockerfile: deploy/Dockerfile
      target: server
    image: wavetex-server
    environment:
      WAVETEX_TOKEN: ${WAVETEX_TOKEN:?set WAVETEX_TOKEN: writes need a bearer token}
      WAVETEX_MAX_UPLOAD_BYTES: ${WAVETEX_MAX_UPLOAD_BYTES:-1073741824}
      WAVETEX_MAX_CONCURRENT_JOBS: ${WAVETEX_MAX_CONCURRENT_JOBS:-2}
    ports:
      - "${WAVETEX_PORT:-8000}:8000"
    volumes:
      - wavetex-data:/data
    healthcheck:
      test: ["CMD", "python3", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/v1/health', timeout=2)"]
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 10s
    restart: unless-stopped

  client:
    build:
      context: ..
      dockerfile: deploy/Dockerfile
      target: client
    image: wavetex-client
    profiles: ["client"]
    depends_on:
      server:
        condition: service_healthy
    command: ["render", "http://server:8000/v1/datasets/${DATASET:-set-DATASET}", "-o", "/out/frame.png"]
    volumes:
      - ./out:/out

volumes:
  wavetex-data:
