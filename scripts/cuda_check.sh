#!/usr/bin/env bash
# The CUDA figures of README Performance in one short run, on a GPU machine with a CUDA torch, OpenCV,
# filelock, PyYAML, tqdm and pytest (no ROS, no Open3D, no bag reader needed):
#
#     bash scripts/cuda_check.sh [OUT_DIR]      # ~6-8 min on an empty compile cache
#
# 1. the CUDA-vs-CPU tests and the compiled (triton) kernels against eager ones; 2. g2sr-bench on the demo bag's frames (--synthetic: rendered in memory)
# with --device cuda, 2-view and 3-view pairs, then 2-view on this machine's CPU for the ratio.
# Each step has its own time limit, so one that hangs leaves the others their time; the JSON reports
# and the log go to OUT_DIR (default: ./out/cuda_check).
set -uo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
OUT_DIR="${1:-$ROOT/out/cuda_check}"
mkdir -p "$OUT_DIR"
OUT_DIR="$(cd "$OUT_DIR" && pwd)"  # absolute: the steps run in $ROOT
cd "$ROOT"
export PYTHONPATH="$ROOT${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
PY="${PYTHON:-python3}"
status=0

step() {  # step LIMIT_S NAME COMMAND...
  local limit="$1" name="$2"
  shift 2
  echo "=== $name (limit ${limit} s)"
  local t0=$SECONDS
  # -k: a step stuck in the driver may ignore SIGTERM
  timeout -k 15 "$limit" "$@" 2>&1 | tee "$OUT_DIR/$name.log"
  local rc=${PIPESTATUS[0]}
  echo "=== $name: exit $rc after $((SECONDS - t0)) s"
  [ "$rc" -eq 0 ] || status=1
}

"$PY" - <<'PY' | tee "$OUT_DIR/machine.log"
import platform, torch, cv2
print("torch", torch.__version__, "cuda", torch.version.cuda, "opencv", cv2.__version__, "python", platform.python_version())
print("gpu", torch.cuda.get_device_name(0) if torch.cuda.is_available() else "NONE")
PY
step 240 tests "$PY" -m pytest -q -p no:cacheprovider -rs tests/g2sr_core/test_pipeline.py tests/g2sr_core/test_triangulate.py \
  tests/g2sr_core/test_render.py tests/g2sr_core/test_flow.py -k "cuda or CUDA"
step 300 bench2_cuda "$PY" -m g2sr_ros.bench --synthetic --views 2 --device cuda --json "$OUT_DIR/bench2_cuda.json"
step 180 bench3_cuda "$PY" -m g2sr_ros.bench --synthetic --views 3 --device cuda --json "$OUT_DIR/bench3_cuda.json"
step 200 bench2_cpu "$PY" -m g2sr_ros.bench --synthetic --views 2 --device cpu --json "$OUT_DIR/bench2_cpu.json"
exit $status
