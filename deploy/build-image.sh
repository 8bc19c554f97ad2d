#!/usr/bin/env bash
# Build the container images of deploy/Dockerfile:
#   deploy/build-image.sh [cpu] [nvidia]        (default: cpu; tags voxlight:cpu, voxlight:nvidia)
# Environment:
#   ENGINE          podman (default when installed) or docker, with any global options
#   ENGINE_ARGS     extra options of `build` (e.g. --ulimit ...)
#   BASE            the base image (default debian:bookworm-slim); when it can be neither
#                   found nor pulled, a base of the same Debian release is built here from
#                   Debian's packages with mmdebstrap and imported as voxlight-base:bookworm
#   PIP_CERT_FILE   a CA bundle for reaching PyPI through a TLS-inspecting proxy (podman)
set -euo pipefail
cd "$(dirname "$0")/.."
ENGINE=${ENGINE:-$(command -v podman >/dev/null && echo podman || echo docker)}
BASE=${BASE:-debian:bookworm-slim}
targets=("$@")
[[ ${#targets[@]} -eq 0 ]] && targets=(cpu)

if ! $ENGINE image inspect "$BASE" >/dev/null 2>&1 && ! timeout 120 $ENGINE pull -q "$BASE" >/dev/null 2>&1; then
  local_base=voxlight-base:bookworm
  if ! $ENGINE image inspect "$local_base" >/dev/null 2>&1; then
    command -v mmdebstrap >/dev/null || {
      echo "build-image: cannot pull $BASE, and mmdebstrap (to build a base) is not installed" >&2; exit 1; }
    echo "build-image: $BASE cannot be pulled; building $local_base from Debian packages"
    mmdebstrap --variant=minbase --include=ca-certificates bookworm - | $ENGINE import - "$local_base"
  fi
  BASE=$local_base
fi

args=(--network host --build-arg "BASE=$BASE")
[[ $ENGINE == podman* ]] && args+=(--format docker)   # keeps the HEALTHCHECK
if [[ -n ${PIP_CERT_FILE:-} ]]; then
  args+=(-v "$PIP_CERT_FILE:/run/pip-cert.pem:ro" --build-arg PIP_CERT=/run/pip-cert.pem)
fi
for t in "${targets[@]}"; do
  # shellcheck disable=SC2086  # ENGINE and ENGINE_ARGS are word lists
  $ENGINE build ${ENGINE_ARGS:-} "${args[@]}" -f deploy/Dockerfile --target "$t" -t "voxlight:$t" .
done
