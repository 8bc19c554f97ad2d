# voxlight images, built from the repository root.  Two targets:
#   cpu      Mesa llvmpipe: runs anywhere, no GPU
#   nvidia   EGL from the NVIDIA driver, which the NVIDIA container toolkit mounts in
#   docker build -f deploy/Dockerfile --target cpu -t voxlight:cpu .
#   docker build -f deploy/Dockerfile --target nvidia -t voxlight:nvidia .
# (podman: add --format docker, or the HEALTHCHECK is dropped).  BASE is plain
# Debian; with no registry at hand, make image builds one from Debian's packages.
ARG BASE=debian:bookworm-slim
FROM ${BASE} AS cpu
ENV DEBIAN_FRONTEND=noninteractive PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
# The system packages come from the same script that `make run` uses.
COPY deploy/install-system-deps.sh /tmp/install-system-deps.sh
RUN /tmp/install-system-deps.sh && rm -rf /var/lib/apt/lists/* /tmp/install-system-deps.sh
# Where PyPI is reached through a TLS-inspecting proxy: its CA bundle, mounted for the build.
ARG PIP_CERT
WORKDIR /opt/voxlight/src
# voxlight/gpu, voxlight/service and voxlight/shaders are links to the top-level folders: COPY
# keeps a folder's links as links, so the folders they point to are copied beside it; the wheel
# pip builds holds their files (tests/test_package_build.py does this build without an engine).
COPY pyproject.toml README.md ./
COPY voxlight voxlight
COPY gpu gpu
COPY service service
COPY shaders shaders
RUN python3 -m venv /opt/voxlight/venv && /opt/voxlight/venv/bin/pip install . \
 && cd / && rm -rf /opt/voxlight/src \
 && useradd --uid 10001 --user-group --create-home voxlight && mkdir /data && chown voxlight:voxlight /data
WORKDIR /home/voxlight
ENV PATH=/opt/voxlight/venv/bin:$PATH VOXLIGHT_HOST=0.0.0.0 VOXLIGHT_PORT=8000 VOXLIGHT_DATA_DIR=/data
USER 10001
VOLUME /data
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=3s --start-period=120s \
  CMD ["python3", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/healthz' % os.environ.get('VOXLIGHT_PORT', '8000'), timeout=2)"]
# One process per GPU: never several uvicorn workers (each would hold a GL context and split the caches).
CMD ["voxlight", "serve"]

FROM cpu AS nvidia
# The toolkit mounts libEGL_nvidia and its glvnd vendor file for the graphics
# capability; naming that file makes a missing driver fail at start-up instead
# of falling back to llvmpipe unnoticed.
ENV NVIDIA_VISIBLE_DEVICES=all NVIDIA_DRIVER_CAPABILITIES=graphics,compute,utility \
    __EGL_VENDOR_LIBRARY_FILENAMES=/usr/share/glvnd/egl_vendor.d/10_nvidia.json
