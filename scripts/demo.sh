#!/usr/bin/env bash
# `make demo`: the whole chain on the default task (singulation), each stage printing its outputs.
#   1. sim-demo   a picture and a summary of the scene;
#   2. teacher    a short ContactExplorer run, to show the stage (curves, checkpoint, the
#                 paper's figures); resumed rather than restarted when run again;
#   3. collect    successful rollouts of a teacher that succeeds, with domain randomisation and
#                 the two simulated depth cameras, into a LeRobot dataset;
#   4. distill    a PointNet student on that dataset, then closed-loop evaluation of teacher and
#                 student on the same seeded episodes through the simulated cameras;
#   5. deploy     the 10 Hz loop against the real-time simulated rig, recorded to a ROS 2 bag.
# A teacher that succeeds takes far longer to train on 2 cores than a demo lasts, so stage 3
# starts from the committed one (data/checkpoints/, made by `pipeline teacher`; its README says
# how). Every stage writes under data/demo/ and a second `make demo` resumes or reuses them.
# Sizes: DEMO_TEACHER_STEPS, DEMO_EPISODES, DEMO_EPOCHS, DEMO_EVAL_EPISODES; DEMO_TEACHER=PATH
# collects from another teacher checkpoint.
set -euo pipefail
PIPELINE=.venv/bin/pipeline
TASK=singulation
STEPS=${DEMO_TEACHER_STEPS:-60000}
EPISODES=${DEMO_EPISODES:-60}
EPOCHS=${DEMO_EPOCHS:-15}
EVAL_EPISODES=${DEMO_EVAL_EPISODES:-16}
OUT=data/demo
TEACHER=${DEMO_TEACHER:-data/checkpoints/${TASK}_teacher.safetensors}
STUDENTS=$OUT/students

stage() { printf '\n== %s (%s)\n' "$1" "$(date +%H:%M:%S)"; }

stage "1/5 simulation demo"
"$PIPELINE" sim-demo

stage "2/5 teacher: a short ContactExplorer run ($STEPS steps)"
RESUME=()
if [[ -f "$OUT/teachers/$TASK/contact_explorer/seed0/last.safetensors" ]]; then RESUME=(--resume); fi
"$PIPELINE" teacher --task "$TASK" --total-steps "$STEPS" --out "$OUT/teachers" "${RESUME[@]}"

if [[ ! -f "$TEACHER" ]]; then
  echo "no teacher checkpoint at $TEACHER: train one (see data/checkpoints/README.md) or set DEMO_TEACHER" >&2
  exit 2
fi

stage "3/5 collect: $EPISODES successful episodes from $TEACHER"
"$PIPELINE" collect --task "$TASK" --teacher "$TEACHER" --episodes "$EPISODES" \
  --out "$OUT/datasets/$TASK"

stage "4/5 distill: PointNet student ($EPOCHS epochs), closed-loop evaluation"
RESUME=()
if [[ -f "$STUDENTS/$TASK/last.safetensors" ]]; then RESUME=(--resume); fi
"$PIPELINE" distill --dataset "$OUT/datasets/$TASK" --teacher "$TEACHER" \
  --out "$STUDENTS/$TASK" --epochs "$EPOCHS" --eval-episodes "$EVAL_EPISODES" "${RESUME[@]}"

# The dry run deploys the committed full student when there is one (data/checkpoints/README.md
# says how it was made and what it scored); else the demo's own short one from stage 4.
FULL_STUDENT=data/checkpoints/${TASK}_student.safetensors
if [[ -f "$FULL_STUDENT" ]]; then
  stage "5/5 deploy --dry-run: the committed full student ($FULL_STUDENT) on the simulated rig"
  "$PIPELINE" deploy --dry-run --task "$TASK" --student "$FULL_STUDENT" \
    --out "$OUT/deploy/$(date +%Y%m%d-%H%M%S)"
else
  stage "5/5 deploy --dry-run: the demo's student on the simulated rig"
  "$PIPELINE" deploy --dry-run --task "$TASK" --students-root "$STUDENTS" \
    --out "$OUT/deploy/$(date +%Y%m%d-%H%M%S)"
fi
stage "done"
if [[ -f "$STUDENTS/$TASK/eval.json" ]]; then
  .venv/bin/python - "$STUDENTS/$TASK/eval.json" "$EPISODES" "$EPOCHS" <<'PY'
import json, sys
ev = json.load(open(sys.argv[1]))
print(f"demo's own student ({sys.argv[2]} episodes, {sys.argv[3]} epochs): "
      f"{100 * ev['student_success']:.0f}% closed loop against the teacher's "
      f"{100 * ev['teacher_success']:.0f}% on the same episodes (stage 4)")
PY
fi
if [[ -f "$FULL_STUDENT" ]]; then
  echo "deployed: the committed full student $FULL_STUDENT (its figures: data/checkpoints/README.md)"
fi
