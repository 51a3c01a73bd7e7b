#!/usr/bin/env bash
# pi0.5-LIBERO on a GPU machine, within ~15 minutes of device time: import LeRobot-format pi05 LIBERO weights (with
# their normalisation statistics), evaluate them on libero_object under each task's own instruction and LIBERO-PRO's
# paraphrases (2 trained, 1 unseen per task), run two MOSAR iterations on two tasks, evaluate again, print both.
#
#   bash scripts/libero_pi05_gpu.sh WEIGHTS_DIR TOKENIZER_DIR [OUT]
#
# WEIGHTS_DIR: a LeRobot pi05 policy directory (model.safetensors, config.json, policy_preprocessor.json,
# policy_postprocessor.json and their .safetensors), e.g. a download of lerobot/pi05_libero; TOKENIZER_DIR holds
# PaliGemma's tokenizer.json. Not run in this project's CI or sessions: they have neither the weights nor a GPU.
set -euo pipefail
cd "$(dirname "$0")/.."
W="${1:?usage: bash scripts/libero_pi05_gpu.sh WEIGHTS_DIR TOKENIZER_DIR [OUT]}"
TOK="${2:?usage: bash scripts/libero_pi05_gpu.sh WEIGHTS_DIR TOKENIZER_DIR [OUT]}"
OUT="${3:-runs/pi05_libero}"
SUITE=mosar.envs.libero:libero_object
export MUJOCO_GL="${MUJOCO_GL:-egl}" HF_HUB_OFFLINE=1
bash scripts/setup.sh --libero
source .venv/bin/activate
t0=$(date +%s)
# LIBERO's sizes: 7-d actions, 8-d state, 224 px images as openpi feeds them; re-plan every 5 steps (openpi's example)
[ -f "$OUT/base/config.json" ] || mosar pi05 --out "$OUT/base" --lerobot "$W" --tokenizer "$TOK" \
  --action-dim 7 --state-dim 8 --image-size 224 --open-loop-steps 5
TASKS=$(python -c "from mosar.envs.suite import get_suite; print(' '.join(get_suite('$SUITE').tasks()[:3]))")
EVAL=(--env-suite "$SUITE" --tasks $TASKS --protocols teacher trained unseen --trials 8 --reps 1
  --time-limit 280 --device cuda --workers 16)
mosar eval --checkpoint "$OUT/base" --out "$OUT/eval_base" "${EVAL[@]}"
echo "[libero_pi05] base evaluated: $(( $(date +%s) - t0 )) s"
# two MOSAR iterations on the first two tasks (their two training paraphrases as students; 56 chunks x 5 = 280 steps)
TRAIN_TASKS=$(echo $TASKS | cut -d' ' -f1-2)
mosar train paper-robolab --checkpoint "$OUT/base" --env-suite "$SUITE" --tasks $TRAIN_TASKS \
  --envs-per-task 16 --teacher-envs-per-task 8 --student-env-split 4 4 --num-student-prompts 2 \
  --episode-chunks 56 --iterations 2 --device cuda --workers 16 --out "$OUT/mosar"
echo "[libero_pi05] trained: $(( $(date +%s) - t0 )) s"
mosar eval --checkpoint "$OUT/mosar" --out "$OUT/eval_mosar" "${EVAL[@]}"
python - "$OUT" <<'EOF'
import json, sys
out = sys.argv[1]
for name in ("eval_base", "eval_mosar"):
    s = json.load(open(f"{out}/{name}/summary.json"))
    rates = {p: round(100 * v["success"], 1) for p, v in s["protocols"].items()}
    print(f"{name}: success % by protocol {rates} ({s['episodes']} episodes, {s['seconds']:.0f} s)")
EOF
echo "[libero_pi05] done: $(( $(date +%s) - t0 )) s"
