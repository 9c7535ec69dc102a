#!/usr/bin/env bash
# The issue-17 benchmark: paired decision fidelity and closed-loop SR, on val_unseen-near and
# val_unseen (VLN-CE step cap 500), every method on the same episodes and corruption draws.
#
#   docs/benchmark/issue17/run.sh OUT [fidelity|closed-loop|all]
#
# Resumable: rerun the same command after a stop (finished episodes are kept). A run folder
# refuses other checkpoints, so new FlowDec (or agent) weights need a new OUT. Sizes come from
# the environment (defaults: the sizes of the committed run, see docs/benchmark/README.md):
#   NF  fidelity episodes per condition     FS  replayed steps per episode
#   NC  closed-loop episodes per condition  NCLEAN  closed-loop clean episodes
#   METHODS  arms (none = unwrapped)        WORKERS  worker processes (1 thread each)
#   BACKEND  FlowDec's backend: torch (default) or onnxruntime (the same records within
#            tolerance, about half the time per frame; docs/benchmark/backends/)
#   ALLOW_CODE_CHANGE=1  resume a folder written by another commit (recorded in its manifest)
set -euo pipefail
OUT=${1:?usage: run.sh OUT [fidelity|closed-loop|all]}
WHAT=${2:-all}
NF=${NF:-30}
FS=${FS:-60}
NC=${NC:-50}
NCLEAN=${NCLEAN:-$NC}
WORKERS=${WORKERS:-1}
METHODS=${METHODS:-none,flowdec,flowdec-c1,dec-dpm,nlm,bilateral,median}
BACKEND=${BACKEND:-torch}
SPLITS=${SPLITS:-val_unseen-near val_unseen}
cd "$(dirname "$0")/../../.."
export PYOPENGL_PLATFORM=egl OMP_NUM_THREADS=1 PYTHONPATH=$PWD
PY=${PY:-python}
COMMON=(--agent lm-agent --decorruptors "$METHODS"
        --decorruptor-arg flowdec.steps=3 --decorruptor-arg flowdec-c1.steps=3
        --decorruptor-arg flowdec.backend="$BACKEND" --decorruptor-arg flowdec-c1.backend="$BACKEND"
        --corruptions destructive --severities 3 --max-steps 500
        --workers "$WORKERS" --threads 1 --no-progress)
if [[ ${ALLOW_CODE_CHANGE:-0} == 1 ]]; then COMMON+=(--allow-code-change); fi
for split in $SPLITS; do
  if [[ $WHAT == fidelity || $WHAT == all ]]; then
    "$PY" -m evaluation.harness.cli "${COMMON[@]}" --split "$split" \
      --episodes "$NF" --clean-episodes "$NF" --measure fidelity --fidelity-steps "$FS" \
      --out "$OUT/$split"
  fi
  if [[ $WHAT == closed-loop || $WHAT == all ]]; then
    "$PY" -m evaluation.harness.cli "${COMMON[@]}" --split "$split" \
      --episodes "$NC" --clean-episodes "$NCLEAN" --warp-episodes 10 --measure closed-loop \
      --out "$OUT/$split"
  fi
done
