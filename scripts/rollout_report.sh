#!/usr/bin/env bash
# Issue 7's acceptance rollouts from a trained Stage II model, in one go:
#   1. a 300-frame two-person and a 300-frame three-person rollout from the rest pose,
#      as generated (seam blending and bone projection on), without the bone projection
#      (--free-bones) and without the seam blending (--no-seam-blend);
#   2. text steering: captions of the training data, three seeds each, 150 frames;
#   3. `hint stats` on all of them beside the ground truth (salsa, interaction);
#   4. headless-Chromium screenshots of the two long rollouts' viewers.
# Usage: scripts/rollout_report.sh MODEL_DIR OUT_DIR [DATA_DIR]
# MODEL_DIR is `hint train diffusion`'s `model/` folder (it names its VAE); DATA_DIR
# defaults to ../shared/data. Needs a release build (`cargo build --release`).
set -euo pipefail
model=${1:?usage: scripts/rollout_report.sh MODEL_DIR OUT_DIR [DATA_DIR]}
out=${2:?usage: scripts/rollout_report.sh MODEL_DIR OUT_DIR [DATA_DIR]}
data=${3:-../shared/data}
hint=${HINT_BIN:-target/release/hint}
mkdir -p "$out"
abs=$(cd "$out" && pwd)

gen() { "$hint" generate --model "$model" "$@" >/dev/null; }

gen --text "salsa dance" --frames 300 --persons 2 --seed 1 --out "$out/long2"
gen --text "salsa dance" --frames 300 --persons 2 --seed 1 --free-bones --out "$out/long2-free"
gen --text "salsa dance" --frames 300 --persons 2 --seed 1 --no-seam-blend --out "$out/long2-noseam"
gen --text "A pulls B; B resists" --frames 300 --persons 3 --seed 1 --out "$out/long3"
gen --text "A pulls B; B resists" --frames 300 --persons 3 --seed 1 --free-bones --out "$out/long3-free"
gen --text "A pulls B; B resists" --frames 300 --persons 3 --seed 1 --no-seam-blend --out "$out/long3-noseam"
# Segments that change over time, each with its own T_N.
gen --text "link arms, walk" --text "high-five, walk" --text "salsa dance" --frames 96 --persons 2 --seed 2 \
    --out "$out/segments"

captions=("salsa dance" "link arms, walk" "A pulls B; B resists" "run, scramble for last seat")
steer=()
for i in "${!captions[@]}"; do
  for seed in 1 2 3; do
    d="$out/steer-$i-seed$seed"
    gen --text "${captions[$i]}" --frames 150 --persons 2 --seed "$seed" --out "$d"
    steer+=("$d")
  done
done

"$hint" stats "$out/long2" "$out/long2-free" "$out/long2-noseam" "$out/long3" "$out/long3-free" "$out/long3-noseam" "$out/segments" \
  --data "$data/cmu-salsa" "$data/cmu-interaction" --json "$out/stats-long.json" | tee "$out/stats-long.txt"
for i in "${!captions[@]}"; do
  echo "== caption $i: ${captions[$i]}"
  "$hint" stats "$out/steer-$i-seed1" "$out/steer-$i-seed2" "$out/steer-$i-seed3" \
    --json "$out/stats-steer-$i.json"
done | tee "$out/stats-steer.txt"

if command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1; then
  python3 scripts/check_viewer.py "$abs/long2/viewer.html" "$out/long2.png" 2 150
  python3 scripts/check_viewer.py "$abs/long3/viewer.html" "$out/long3.png" 3 150
else
  echo "chromium not found: skipping the viewer screenshots (apt install chromium)" >&2
fi
