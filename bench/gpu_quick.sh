#!/usr/bin/env bash
# The benchmarks' GPU set on an NVIDIA machine in one go, within about 8 minutes: the quick set
# (sampling rate, frame, frame cost, illumination, scaling, refinement step) and the poster
# comparison on a 512x512x1100 volume (bench/poster.py), on EGL through the NVIDIA driver.
# Writes one JSON, bench/results/gpu_nvidia.json (and $OUT/gpu_nvidia.json where $OUT is set).
#
#   bash bench/gpu_quick.sh --prepare   # here, once, with PyPI and Debian reachable: fills .gpu/
#                                       # (git-ignored): wheels, the GL dispatch libraries, the CT head
#   bash bench/gpu_quick.sh             # on the GPU machine, from the repository root, with .gpu/ there
#   bash bench/gpu_quick.sh --tiny      # the same logic at tiny sizes on any renderer (llvmpipe too)
#
# The GPU machine has Python 3.12 with numpy and matplotlib but no moderngl, no GL dispatch
# libraries and no network: --prepare downloads what is missing into .gpu/, and the run installs
# it from there (nothing is fetched), links the working tree in as the `voxlight` package (the
# layout of pyproject.toml's package-dir), and points glvnd's EGL at the NVIDIA vendor library.
# With the device tool: run(command="bash bench/gpu_quick.sh", carry=[".gpu"], timeout_s=540); the
# runs stop within BUDGET_S (default 450 s) after the set-up, the poster first.
# The VTK peer is not in the set: the VTK wheel is larger than what may travel (64 MiB).
set -uo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
STORE=$ROOT/.gpu
MODE=gpu
case "${1:-}" in
  --prepare) MODE=prepare ;;
  --tiny) MODE=tiny ;;
  "") ;;
  *) echo "usage: bash bench/gpu_quick.sh [--prepare | --tiny]" >&2; exit 2 ;;
esac

# Versions the development machine's .venv runs (pinned so both machines run the same code).
MODERNGL=5.13.0
GLCONTEXT=3.2.0
NIBABEL=5.5.0
DEVICE_PYTHON=3.12
GL_DEBS="libegl1 libglvnd0 libopengl0 libgl1 libglx0 libgles2"

if [ "$MODE" = prepare ]; then
  set -e
  mkdir -p "$STORE/wheels" "$STORE/debs" "$STORE/data/ct_head_cthead"
  py=${PYTHON:-python3}
  local_version=$($py -c 'import sys; print(f"{sys.version_info[0]}.{sys.version_info[1]}")')
  for version in $DEVICE_PYTHON $local_version; do  # the local one for --tiny in a bare venv
    $py -m pip download -q --no-deps --only-binary=:all: --python-version "$version" --implementation cp \
      --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
      -d "$STORE/wheels" "moderngl==$MODERNGL" "glcontext==$GLCONTEXT"
  done
  $py -m pip download -q --no-deps --only-binary=:all: -d "$STORE/wheels" "nibabel==$NIBABEL" \
    packaging typing_extensions "importlib_resources>=5.12"  # nibabel's needs (the last below Python 3.12)
  apt_opts=(-oAPT::Architecture=amd64 -oAPT::Architectures=amd64 -oDir::State::Lists=/tmp/gpu-quick-apt)
  mkdir -p /tmp/gpu-quick-apt/partial
  apt-get "${apt_opts[@]}" -qq update
  (cd "$STORE/debs" && apt-get "${apt_opts[@]}" -qq download $GL_DEBS)
  cp "${VOXLIGHT_SHARED_DATA:-$ROOT/../shared/data}/ct_head_cthead/cthead.nii.gz" "$STORE/data/ct_head_cthead/"
  du -sh "$STORE"
  ls "$STORE"/wheels "$STORE"/debs
  exit 0
fi

[ -d "$STORE/wheels" ] || { echo "no $STORE/wheels: run 'bash bench/gpu_quick.sh --prepare' first" >&2; exit 2; }
START=$(date +%s)
WORK=$(mktemp -d /tmp/gpu-quick.XXXXXX)
PY=${PYTHON:-python3}

# GL: the dispatch libraries (libglvnd) and the NVIDIA EGL vendor.
if [ "$MODE" = gpu ]; then
  for f in "$STORE"/debs/*.deb; do dpkg -x "$f" /; done
  ldconfig
  for vendor in /usr/local/nvidia/share/glvnd/egl_vendor.d/10_nvidia.json /usr/share/glvnd/egl_vendor.d/10_nvidia.json; do
    if [ -f "$vendor" ]; then export __EGL_VENDOR_LIBRARY_FILENAMES=$vendor; break; fi
  done
  # the vendor library (libEGL_nvidia.so.0) where the driver's folder is mounted; another EGL
  # device than the first: GLCONTEXT_DEVICE_INDEX=N (glcontext reads it)
  [ -d /usr/local/nvidia/lib64 ] && export LD_LIBRARY_PATH=/usr/local/nvidia/lib64${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}
  nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader > "$WORK/card.txt" 2>&1 || true
  echo "card: $(cat "$WORK/card.txt")"
fi

# Python: moderngl, glcontext, nibabel from the store; the working tree as the voxlight package
# (python -P: the checkout's own voxlight/ folder, which lacks gpu/, must not shadow it).
$PY -m pip install -q --no-index --no-deps --no-compile --target "$WORK/site" --find-links "$STORE/wheels" \
  moderngl glcontext nibabel packaging typing_extensions || exit 3
$PY -c 'import sys; sys.exit(sys.version_info >= (3, 12))' && \
  $PY -m pip install -q --no-index --no-deps --target "$WORK/site" --find-links "$STORE/wheels" importlib_resources
mkdir -p "$WORK/src/voxlight"
for f in "$ROOT"/voxlight/*; do ln -s "$f" "$WORK/src/voxlight/"; done
for d in gpu shaders service; do ln -s "$ROOT/$d" "$WORK/src/voxlight/$d"; done
export PYTHONPATH=$WORK/src:$WORK/site${PYTHONPATH:+:$PYTHONPATH}
export VOXLIGHT_SHARED_DATA=$STORE/data PYTHONUNBUFFERED=1 MPLBACKEND=Agg

$PY -P - > "$WORK/gl.json" <<'EOF' || { cat "$WORK/gl.json"; echo "no GL 4.3 context" >&2; exit 3; }
import json
from voxlight.gpu.context import create_context, describe
print(json.dumps(describe(create_context())))
EOF
echo "GL: $(cat "$WORK/gl.json")"
if [ "$MODE" = gpu ] && ! grep -qi nvidia "$WORK/gl.json"; then
  echo "EGL did not give the NVIDIA driver (see GL above); stopping" >&2; exit 3
fi

# name | seconds allowed | command (tiny: small sizes, results named *_quick so git ignores them).
# The poster first (the figures the GPU is needed for); every run within what is left of BUDGET_S.
if [ "$MODE" = gpu ]; then
  BUDGET_S=${BUDGET_S:-450}
  RUNS=(
    "poster|240|bench/poster.py --out poster_gpu"
    "sampling_rate|30|bench/sampling_rate.py"
    "frame|60|bench/frame.py --quick --repeat 5 --out frame_gpu"
    "frame_cost|60|bench/frame_cost.py --out frame_cost_gpu"
    "raycast_variants|45|bench/raycast_variants.py --out raycast_variants_gpu 8x8 16x16 32x4 32x8 64x1 8x4"
    "refinement_step|30|bench/refinement_step.py --out refinement_step_gpu"
    "illumination|90|bench/illumination.py --quick --tag gpu --no-plot"
    "scaling|90|bench/scaling.py --quick"
  )
else
  RUNS=(
    "poster|300|bench/poster.py --tiny --out poster_tiny_quick"
    "sampling_rate|60|bench/sampling_rate.py --size 48 --samples 16"
    "frame|300|bench/frame.py --quick --size 48 --repeat 1 --out frame_tiny_quick"
    "frame_cost|300|bench/frame_cost.py --size 48 --repeat 1 --out frame_cost_tiny_quick"
    "raycast_variants|300|bench/raycast_variants.py --size 48 --frames 1 --modes diffuse --out raycast_variants_tiny_quick 8x8 16x4"
    "refinement_step|300|bench/refinement_step.py --per-step 1 --steps 1"
  )
  BUDGET_S=${BUDGET_S:-900}
fi
for run in "${RUNS[@]}"; do
  IFS='|' read -r name limit cmd <<< "$run"
  left=$(( BUDGET_S - ($(date +%s) - START) ))
  if [ "$left" -lt 20 ]; then echo "== $name: skipped, $left s of the budget left"; continue; fi
  [ "$limit" -gt "$left" ] && limit=$left
  echo "== $name ($cmd, at most $limit s; $(( $(date +%s) - START )) s so far)"
  t0=$(date +%s)
  timeout "$limit" $PY $cmd > "$WORK/$name.json" 2> "$WORK/$name.err"
  echo $? > "$WORK/$name.rc"
  echo $(( $(date +%s) - t0 )) > "$WORK/$name.s"
  echo "   rc $(cat "$WORK/$name.rc") in $(cat "$WORK/$name.s") s"
done

RESULT=$ROOT/bench/results/gpu_nvidia.json
[ "$MODE" = tiny ] && RESULT=$ROOT/bench/results/gpu_tiny_quick.json
WORK=$WORK MODE=$MODE START=$START RESULT=$RESULT $PY -P - <<'EOF'
import json, os, subprocess, time
from pathlib import Path
work = Path(os.environ["WORK"])
def text(p):
    return p.read_text().strip() if p.exists() else None
def git(*a):
    return subprocess.run(["git", *a], capture_output=True, text=True).stdout.strip() or None
runs = {}
for rc_file in sorted(work.glob("*.rc")):
    name = rc_file.stem
    out = text(work / f"{name}.json") or ""
    try:
        parsed = json.loads(out) if out else None
    except json.JSONDecodeError:
        parsed = None
    runs[name] = {"rc": int(text(rc_file)), "seconds": int(text(work / f"{name}.s")),
                  "result": parsed, "stderr_tail": (text(work / f"{name}.err") or "")[-3000:]}
result = {"benchmark": "gpu_quick", "mode": os.environ["MODE"], "card": text(work / "card.txt"),
          "gl": json.loads(text(work / "gl.json")), "egl_vendor": os.environ.get("__EGL_VENDOR_LIBRARY_FILENAMES"),
          "commit": git("rev-parse", "--short", "HEAD"), "date": time.strftime("%Y-%m-%d %H:%M:%S %z"),
          "wall_s": int(time.time()) - int(os.environ["START"]), "runs": runs}
poster = (runs.get("poster") or {}).get("result") or {}
result["poster_targets"] = poster.get("targets")
text_out = json.dumps(result, indent=2)
Path(os.environ["RESULT"]).write_text(text_out + "\n")
if os.environ.get("OUT"):
    Path(os.environ["OUT"], Path(os.environ["RESULT"]).name).write_text(text_out + "\n")
print(json.dumps({k: result[k] for k in ("card", "gl", "wall_s", "poster_targets")}, indent=2))
print("runs:", {k: (v["rc"], v["seconds"]) for k, v in runs.items()})
print("written:", os.environ["RESULT"])
EOF
failed=$(grep -L '^0$' "$WORK"/*.rc | wc -l)
rm -rf "$WORK"
[ "$failed" -eq 0 ]
