# The service and a one-shot render client.
#
#   WAVETEX_TOKEN=... docker compose -f deploy/compose.yaml up -d server
#   DATASET=ID docker compose -f deploy/compose.yaml run --rm client
#
# (podman: `podman-compose` reads the same file.) Data lives in the named volume
# wavetex-data; see the README's deployment section for upgrades and backups.
#
# The object-store variant (profile s3): containers in an S3-compatible bucket, served by
# two server processes (ports 8000 and 8001), as if on two machines: each has its own data
# volume (catalog cache, uploads, jobs), and the bucket is all they share (the datasets'
# records and claims beside the containers: a dataset encoded by one is served by both).
# MinIO stands in for the bucket here; for another endpoint set WAVETEX_STORE,
# WAVETEX_S3_ENDPOINT_URL (empty for AWS) and the AWS_* variables, and start only the
# servers.
#
#   WAVETEX_TOKEN=... S3_SECRET_KEY=... docker compose -f deploy/compose.yaml --profile s3 \
#       up -d server-s3 server-s3-b
name: wavetex

x-server-s3: &server-s3
  build: &server-s3-build
    context: ..
    dockerfile: deploy/Dockerfile
    target: server
    args:
      EXTRAS: server,s3  # boto3 (the s3 extra)
  image: wavetex-server-s3
  profiles: ["s3"]
  environment: &server-s3-environment
    WAVETEX_TOKEN: "${WAVETEX_TOKEN:?set WAVETEX_TOKEN: writes need a bearer token}"
    WAVETEX_MAX_UPLOAD_BYTES: ${WAVETEX_MAX_UPLOAD_BYTES:-1073741824}
    WAVETEX_MAX_CONCURRENT_JOBS: ${WAVETEX_MAX_CONCURRENT_JOBS:-2}
    WAVETEX_STORE: ${WAVETEX_STORE:-s3://wavetex/site}
    WAVETEX_S3_ENDPOINT_URL: ${WAVETEX_S3_ENDPOINT_URL-http://minio:9000}
    AWS_ACCESS_KEY_ID: ${AWS_ACCESS_KEY_ID:-${S3_ACCESS_KEY:-wavetex}}
    AWS_SECRET_ACCESS_KEY: ${AWS_SECRET_ACCESS_KEY:-${S3_SECRET_KEY:?set S3_SECRET_KEY (MinIO's password) or AWS_SECRET_ACCESS_KEY}}
    AWS_DEFAULT_REGION: ${AWS_DEFAULT_REGION:-us-east-1}
  depends_on:
    bucket:
      condition: service_completed_successfully
  healthcheck:
    test: ["CMD", "python3", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/v1/health', timeout=2)"]
    interval: 10s
    timeout: 3s
    retries: 3
    start_period: 10s
  restart: unless-stopped

services:
  server:
    build:
      context: ..
      dockerfile: deploy/Dockerfile
      target: server
    image: wavetex-server
    environment:
      WAVETEX_TOKEN: "${WAVETEX_TOKEN:?set WAVETEX_TOKEN: writes need a bearer token}"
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

  server-s3:
    <<: *server-s3
    ports:
      - "${WAVETEX_PORT:-8000}:8000"
    volumes:
      - wavetex-s3-data:/data  # this server's own: a data dir is held by one live server

  server-s3-b:
    <<: *server-s3
    ports:
      - "${WAVETEX_PORT_B:-8001}:8000"
    volumes:
      - wavetex-s3-data-b:/data

  minio:
    image: minio/minio:${MINIO_TAG:-RELEASE.2025-04-22T22-12-26Z}
    profiles: ["s3"]
    command: ["server", "/data"]
    environment:
      MINIO_ROOT_USER: ${S3_ACCESS_KEY:-wavetex}
      MINIO_ROOT_PASSWORD: "${S3_SECRET_KEY:?set S3_SECRET_KEY: MinIO's password (8+ characters)}"
    volumes:
      - wavetex-minio:/data
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 5s
      timeout: 3s
      retries: 10

  bucket:  # one shot: makes the bucket of WAVETEX_STORE when it is missing
    build: *server-s3-build
    image: wavetex-server-s3
    profiles: ["s3"]
    depends_on:
      minio:
        condition: service_healthy
    environment: *server-s3-environment
    entrypoint: ["python3", "-c"]
    command:
      - |
        import os, boto3, urllib.parse
        bucket = urllib.parse.urlsplit(os.environ["WAVETEX_STORE"]).netloc
        s3 = boto3.client("s3", endpoint_url=os.environ.get("WAVETEX_S3_ENDPOINT_URL") or None)
        if bucket not in [b["Name"] for b in s3.list_buckets()["Buckets"]]:
            s3.create_bucket(Bucket=bucket)
    restart: "no"

volumes:
  wavetex-data:
  wavetex-s3-data:
  wavetex-s3-data-b:
  wavetex-minio:
