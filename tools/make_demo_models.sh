#!/usr/bin/env bash
# Makes the models that `asmcheck demo` ships with (asmcheck/models/stages/, asmcheck/models/similarity/).
#
#   bash tools/make_demo_models.sh WORKDIR      (about 2 hours on 2 cores; WORKDIR needs ~3 GB)
#
# 1. simulate 12 correct sessions; train group stage models on them (they cut the actions of the
#    fine-tuning sessions) and the single stage classifier the demo ships (96 px, 10 epochs);
# 2. simulate the fine-tuning sessions: 16 correct, 14 with a wrong-motion action (seeds 40-51,
#    100-103, 120-129, 140-145; operators 0-11: none of them is in the demo);
# 3. analyse them (MediaPipe thresholds for the rendered hand, as the demo analyses);
# 4. pretrain the Siamese model on 300 simulated operators' actions from the simulator's motion
#    model (sim:300, nothing rendered), then fine-tune it on the analysed sessions' actions;
# 5. register a correct session as the template and calibrate the threshold on the fine-tuning
#    sessions (`asmcheck eval score`), written to calibration.json beside the model.
# Results vary slightly from run to run (thread scheduling in training); docs/benchmarks.md gives the
# figures of the shipped model.
set -euo pipefail
WORK=${1:?usage: make_demo_models.sh WORKDIR}
HERE=$(cd "$(dirname "$0")/.." && pwd)
A="$HERE/.venv/bin/asmcheck"
mkdir -p "$WORK" && cd "$WORK"
K=(--set settings.keypoints.detection_confidence=0.3 --set settings.keypoints.presence_confidence=0.2 --set settings.keypoints.tracking_confidence=0.2)
sim() { [ -f "$1/session.json" ] || "$A" simulate "$1" --seed "$2" --operator "$3" --deviation "$4" --scale 0.5 --fps 10; }

for i in $(seq 0 11); do sim "s$i" $((40 + i)) "$i" none; done
[ -f stages/manifest.json ] || "$A" train stages --sessions s0 s1 s2 s3 s4 s6 s7 s8 s9 s10 s11 s5 --mode group --out stages
[ -f single/manifest.json ] || "$A" train stages --sessions s0 s1 s2 s3 s4 s6 s7 s8 s9 s10 s11 s5 --mode single --imgsz 96 --epochs 10 --out single
G=(--set "settings.stages.models=\"$WORK/stages\"")

for i in 0 1 2 3; do sim "w$i" $((100 + i)) $((8 + i)) wrong-motion; done
for i in $(seq 0 9); do sim "x$i" $((120 + i)) $(((i * 3) % 12)) wrong-motion; done
for i in $(seq 0 5); do sim "c$i" $((140 + i)) $(((i * 5 + 1) % 12)) none; done
FT=(s0 s1 s2 s3 s4 s6 s7 s8 s10 s11 w0 w1 w2 w3 x0 x1 x2 x3 x4 x5 x6 x7 x8 x9 c0 c1 c2 c3 c4 c5)
mkdir -p ft && for s in "${FT[@]}" s9; do
  "$A" analyze "$s" "${K[@]}" "${G[@]}" || true   # exit code 0/1 is the verdict (none yet without a model)
  [ "$s" = s9 ] || ln -sfn "$WORK/$s" "ft/$s"
done

[ -f base/model.json ] || "$A" train similarity --data sim:300 --epochs 15 --out base
[ -f model/model.json ] || "$A" train similarity --data "sessions:$WORK/ft" --init base --out model
T=(--set "templates.dir=\"$WORK/templates\"")
[ -d templates ] || "$A" template add s9 --templates templates "${K[@]}" "${G[@]}"
"$A" eval score --sessions "${FT[@]}" --model model "${K[@]}" "${G[@]}" "${T[@]}" | tee evalscore.txt
python3 - "$WORK" <<'EOF'
import json, re, sys
from pathlib import Path
work = Path(sys.argv[1])
last = (work / "evalscore.txt").read_text().strip().splitlines()[-1]
m = re.match(r"threshold: ([0-9.]+)\s+\(accuracy ([0-9.]+), ROC-AUC ([0-9.]+) over (\d+) scored actions\)", last)
th, acc, auc, n = float(m[1]), float(m[2]), float(m[3]), int(m[4])
cal = {"threshold": th, "accuracy": acc, "roc_auc": auc, "actions": n, "how": "asmcheck eval score on the 30 fine-tuning sessions (tools/make_demo_models.sh)"}
(work / "model" / "calibration.json").write_text(json.dumps(cal, indent=2) + "\n")
print(f"wrote {work / 'model' / 'calibration.json'}: threshold {th}")
EOF
# into the package: the similarity model as it is, the stage classifier's weights in float16 (half the size)
"$HERE/.venv/bin/python" "$HERE/tools/package_demo_models.py" "$WORK" "$HERE/asmcheck/models"
