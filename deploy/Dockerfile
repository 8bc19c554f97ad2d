# voxlight service image: Mesa EGL (llvmpipe) by default; on a GPU node the
# NVIDIA container runtime injects the driver's EGL and VOXLIGHT_GL_BACKEND=egl
# picks it up.  Build from the repository root:
#   docker build -f deploy/Dockerfile -t voxlight .
FROM python:3.11-slim-bookworm
RUN apt-get update \
 && apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1 \
 && rm -rf /var/lib/apt/lists/*
# NVIDIA: expose graphics (EGL) as well as compute to the container
ENV NVIDIA_DRIVER_CAPABILITIES=graphics,compute,utility \
    VOXLIGHT_HOST=0.0.0.0 \
    VOXLIGHT_PORT=8000 \
    VOXLIGHT_DATA_DIR=/data \
    PYTHONUNBUFFERED=1
WORKDIR /app
COPY pyproject.toml README.md ./
COPY voxlight voxlight
COPY gpu gpu
COPY service service
COPY shaders shaders
RUN pip install --no-cache-dir . && useradd --uid 10001 --create-home voxlight \
 && mkdir -p /data && chown voxlight /data
USER voxlight
VOLUME /data
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=3s CMD python -c "import urllib.request,os; urllib.request.urlopen(f'http://127.0.0.1:{os.environ.get(\"VOXLIGHT_PORT\",\"8000\")}/healthz', timeout=2)"
# One process per GPU: never several uvicorn workers (one GL context each would split the caches).
CMD ["voxlight", "serve"]
