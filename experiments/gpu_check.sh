#!/usr/bin/env bash
# The GPU speed check, one prepared script: bash experiments/gpu_check.sh [--dry_run]
#
# On a GPU machine (no internet; python3 with jax[cuda], flax, optax, ...): it puts the checkout
# on PYTHONPATH (no pip install), checks `import dnet_jax` and the pyproject dependencies, then runs
#   (a) python -m dnet_jax.bench --only inference, bf16, 192x640, batches 1 8 64;
#   (b) python -m dnet_jax.bench --only train pipeline, bf16, 192x640, batch 12;
# each under a timeout (8 minutes in all), and writes under $OUT (default ./gpu_check_out):
#   gpu_check.log, nvidia-smi.txt, bench_infer.json, bench_train.json, summary.json.
# summary.json gives each target (suite.TARGETS) beside its figure and pass = the comparison:
#   inference images/s at batch 64 >= 3000; train samples/s at batch 12 >= 220;
#   input pipeline samples/s >= train samples/s; loader-fed step / cached step <= 1.10.
# --dry_run: the same steps on the CPU (JAX_PLATFORMS=cpu) at CI sizes: --quick, f32, inference
# batch 2, train batch 2; pass/fail there only exercise the comparison.
# Exit status: 0 when every step wrote its JSON (whatever the targets say), 1 when one failed,
# 2 for a bad flag. PYTHON (default python3) names the interpreter.
set -u -o pipefail

usage="usage: bash experiments/gpu_check.sh [--dry_run]"
dry=0
for a in "$@"; do
  case "$a" in
    --dry_run) dry=1 ;;
    -h | --help) echo "$usage" && exit 0 ;;
    *) echo "error: unknown flag '$a' ($usage)" >&2 && exit 2 ;;
  esac
done

# The only differences between the two modes: platform, precision, sizes and time limits (s).
if [ "$dry" = 1 ]; then
  MODE=dry_run PLATFORM=cpu PRECISION=f32 SIZE=--quick INFER_BATCHES="2" TRAIN_BATCH=2
  T_ENV=120 T_INFER=300 T_TRAIN=600
else
  MODE=gpu PLATFORM=cuda PRECISION=bf16 SIZE= INFER_BATCHES="1 8 64" TRAIN_BATCH=12
  T_ENV=60 T_INFER=140 T_TRAIN=270
fi
TARGET_BATCH=${INFER_BATCHES##* } # the last inference batch is the one of the target

cd "$(dirname "$0")/.." || exit 1
REPO=$(pwd)
PYTHON=${PYTHON:-python3}
export JAX_PLATFORMS=$PLATFORM PYTHONPATH="$REPO${PYTHONPATH:+:$PYTHONPATH}"
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-${TMPDIR:-/tmp}/dnet_jax_gpu_check_xla}
default_out=""
if [ -z "${OUT:-}" ]; then
  OUT=$REPO/gpu_check_out default_out=1
fi
mkdir -p "$OUT" || exit 1
LOG=$OUT/gpu_check.log
: >"$LOG"
log() { echo "[$(date +%T)] $*" | tee -a "$LOG" >&2; }
[ -n "$default_out" ] && log "OUT is unset: writing to $OUT"
log "mode $MODE: JAX_PLATFORMS=$PLATFORM precision $PRECISION, inference batches $INFER_BATCHES," \
  "train batch $TRAIN_BATCH ${SIZE:-(full sizes)}; python $PYTHON; repository $REPO on PYTHONPATH"
t0=$SECONDS
failed=0

step() { # step NAME LIMIT_S OUTFILE COMMAND...: the command's stdout to OUTFILE, stderr to the log
  local name=$1 limit=$2 outfile=$3 t=$SECONDS rc cmd
  shift 3
  cmd="$*"
  log "$name: ${cmd%%$'\n'*} (timeout ${limit}s)" # an inline script: its first line only
  timeout --kill-after=10 "$limit" "$@" >"$outfile" 2>>"$LOG"
  rc=$?
  log "$name: exit $rc after $((SECONDS - t)) s"
  [ "$rc" = 0 ] || failed=1
  return "$rc"
}

smi() { # nvidia-smi's view (a line saying there is none on a CPU machine)
  echo "== $1"
  if command -v nvidia-smi >/dev/null; then
    nvidia-smi
    nvidia-smi --query-gpu=name,memory.used,memory.total,clocks.sm,temperature.gpu --format=csv
  else
    echo "no nvidia-smi on this machine"
  fi
}
smi "before" >"$OUT/nvidia-smi.txt" 2>&1

# shellcheck disable=SC2016
step environment "$T_ENV" "$OUT/environment.txt" "$PYTHON" -c '
import importlib.metadata as md, re, sys, tomllib
deps = tomllib.load(open("pyproject.toml", "rb"))["project"]["dependencies"]
names = [re.split(r"[<>=!~ ;\[]", d, maxsplit=1)[0] for d in deps]
missing = []
for n in names:
    try:
        md.version(n)
    except md.PackageNotFoundError:
        missing.append(n)
import jax
import dnet_jax, dnet_jax.bench  # the benchmark path imports none of the optional dependencies
print(f"python {sys.version.split()[0]}, jax {jax.__version__}, backend {jax.default_backend()},"
      f" devices {jax.devices()}, dnet_jax from {dnet_jax.__file__}")
print("pyproject dependencies missing here:", " ".join(missing) or "none")
'
env_rc=$?
cat "$OUT/environment.txt" >>"$LOG" && rm -f "$OUT/environment.txt"
[ "$env_rc" = 0 ] || {
  log "the environment check failed (its error is above): no benchmark run"
  exit 1
}

bench=("$PYTHON" -m dnet_jax.bench $SIZE --precision "$PRECISION" --dgc_loss_weight 0)
# shellcheck disable=SC2086
step inference "$T_INFER" "$OUT/bench_infer.json" "${bench[@]}" --only inference \
  --infer_batches $INFER_BATCHES
step train "$T_TRAIN" "$OUT/bench_train.json" "${bench[@]}" --only train pipeline \
  --train_batch "$TRAIN_BATCH"
smi "after" >>"$OUT/nvidia-smi.txt" 2>&1

"$PYTHON" - "$OUT" "$MODE" "$TARGET_BATCH" "$failed" >"$OUT/summary.json" 2>>"$LOG" <<'EOF' ||
import json, operator, sys
from pathlib import Path

out, mode, batch, failed = Path(sys.argv[1]), sys.argv[2], sys.argv[3], sys.argv[4] == "1"


def load(name):
    try:
        return json.loads((out / name).read_text())
    except (OSError, ValueError):
        return {}


def get(d, *keys):
    for k in keys:
        d = d.get(k) if isinstance(d, dict) else None
    return d


infer, train = load("bench_infer.json"), load("bench_train.json")
targets = infer.get("targets") or train.get("targets") or {}
train_figure = get(train, "train_step", "runs", "dgc_loss_weight=0", "samples_per_s")
checks = [  # name, figure, op, target
    ("inference_images_per_s", get(infer, "depth_inference", "batches", batch, "images_per_s"),
     ">=", targets.get("gpu_images_per_s_b64_bf16")),
    ("train_samples_per_s", train_figure, ">=", targets.get("gpu_train_samples_per_s_b12")),
    ("pipeline_samples_per_s", get(train, "input_pipeline", "samples_per_s"), ">=", train_figure),
    ("loaded_over_cached", get(train, "input_pipeline", "loaded_over_cached"),
     "<=", targets.get("loaded_over_cached")),
]
ops = {">=": operator.ge, "<=": operator.le}
rows = [
    {"name": n, "figure": f, "op": op, "target": t,
     "pass": f is not None and t is not None and ops[op](f, t)}
    for n, f, op, t in checks
]
print(json.dumps({
    "mode": mode,
    "device_kind": get(infer, "machine", "device_kind") or get(train, "machine", "device_kind"),
    "precision": get(infer, "config", "precision"),
    "inference": {"batch": int(batch), "hw": get(infer, "config", "inference_hw")},
    "train": {"batch": get(train, "config", "train_batch"), "hw": get(train, "config", "train_hw")},
    "checks": rows,
    "all_pass": all(r["pass"] for r in rows),
    "steps_ok": not failed,
}, indent=1))
EOF
  failed=1
log "summary: $(tr -s '\n ' ' ' <"$OUT/summary.json")"
log "done in $((SECONDS - t0)) s; files in $OUT: $(ls "$OUT" | tr '\n' ' ')"
exit "$failed"
