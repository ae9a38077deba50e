#!/usr/bin/env bash
# `make demo`: the stages that run on defaults today, each printing its outputs.
#   1. the simulation demo of the default task (a picture and a summary);
#   2. a short ContactExplorer teacher run on it (curves, checkpoint, the paper's figures),
#      resumed rather than restarted when run again.
# The rest of the chain (collect -> distill -> deploy --dry-run) needs a teacher that succeeds
# on the default task, which 2 CPU cores do not train in a demo's time; see the README.
set -euo pipefail
PIPELINE=.venv/bin/pipeline
STEPS=${DEMO_TEACHER_STEPS:-60000}
OUT=data/demo/teachers
"$PIPELINE" sim-demo
RESUME=()
if [[ -f "$OUT/singulation/contact_explorer/seed0/last.safetensors" ]]; then RESUME=(--resume); fi
"$PIPELINE" teacher --total-steps "$STEPS" --out "$OUT" "${RESUME[@]}"
