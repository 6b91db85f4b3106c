# wavetex images: `server` (wavetex serve) and `client` (headless rendering on EGL).
#
#   podman build -f deploy/Dockerfile --target server -t wavetex-server CONTEXT
#   podman build -f deploy/Dockerfile --target client -t wavetex-client CONTEXT
#
# CONTEXT holds the project (pyproject.toml, README.md, encoder/, server/, client/, shaders/,
# benchmarks/wavetex/); deploy/smoke.sh makes one from the checkout. Build arguments:
#   BASE  the Debian base (default debian:bookworm-slim; any Debian 12 image with apt)
#   PIP_CERT  the CA bundle pip trusts (default: the image's own; a build behind a
#         TLS-inspecting proxy mounts the host's bundle and names it here)
#   EGL   client only: "mesa" (Mesa's EGL, llvmpipe on CPU hosts; the default) or "nvidia"
#         (only libglvnd: the NVIDIA Container Toolkit mounts the driver's EGL at run time,
#         `--gpus all` or `--device nvidia.com/gpu=all`)
ARG BASE=debian:bookworm-slim

FROM ${BASE} AS python
RUN apt-get update \
 && apt-get install -y --no-install-recommends python3 ca-certificates \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --create-home --uid 10001 wavetex

FROM python AS build
RUN apt-get update \
 && apt-get install -y --no-install-recommends python3-venv \
 && rm -rf /var/lib/apt/lists/*
COPY pyproject.toml README.md /src/
COPY encoder /src/encoder
COPY server /src/server
COPY client /src/client
COPY shaders /src/shaders
# wavetex.check and wavetex.bench (setuptools wants every mapped package folder)
COPY benchmarks/wavetex /src/benchmarks/wavetex
# Non-editable installs, one virtual environment per image.
ARG PIP_CERT=/etc/ssl/certs/ca-certificates.crt
# the server's extras: server,s3 for the object-store variant (deploy/compose.yaml, profile s3)
ARG EXTRAS=server
RUN python3 -m venv /opt/server \
 && PIP_CERT=$PIP_CERT /opt/server/bin/pip install --no-cache-dir --quiet "/src[$EXTRAS]"
RUN python3 -m venv /opt/client \
 && PIP_CERT=$PIP_CERT /opt/client/bin/pip install --no-cache-dir --quiet "/src[scenes,remote,demo]"

FROM python AS server
COPY --from=build /opt/server /opt/server
RUN mkdir /data && chown wavetex:wavetex /data
USER wavetex
ENV PATH=/opt/server/bin:$PATH WAVETEX_DATA_DIR=/data WAVETEX_HOST=0.0.0.0 WAVETEX_PORT=8000
VOLUME /data
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=3s --start-period=10s --retries=3 \
  CMD ["python3", "-c", "import os, urllib.request; urllib.request.urlopen(f'http://127.0.0.1:{os.environ[\"WAVETEX_PORT\"]}/v1/health', timeout=2)"]
ENTRYPOINT ["wavetex", "serve"]

FROM python AS client
ARG EGL=mesa
RUN case "$EGL" in \
      mesa) pkgs="libegl1 libegl-mesa0 libgl1-mesa-dri libgl1 libopengl0" ;; \
      nvidia) pkgs="libegl1 libgl1 libopengl0" ;; \
      *) echo "EGL must be mesa or nvidia, not $EGL" >&2; exit 1 ;; \
    esac \
 && apt-get update \
 && apt-get install -y --no-install-recommends $pkgs \
 && rm -rf /var/lib/apt/lists/*
COPY --from=build /opt/client /opt/client
USER wavetex
WORKDIR /home/wavetex
ENV PATH=/opt/client/bin:$PATH PYOPENGL_PLATFORM=egl
ENTRYPOINT ["wavetex"]
CMD ["--help"]
