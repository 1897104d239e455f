#!/usr/bin/env bash
# Makes the models that `asmcheck demo` ships with (asmcheck/models/stages/, asmcheck/models/similarity/).
#
#   bash tools/make_demo_models.sh WORKDIR      (about 2 hours on 2 cores; WORKDIR needs ~3 GB)
#
# 1. simulate 12 correct sessions; train group stage models on them and the single stage classifier
#    the demo ships (96 px, 10 epochs);
# 2. simulate the fine-tuning suites (every deviation mode: 2 sessions each of seed 202 and 3 of seed
#    404, operators 3000-3999) and a calibration suite (8 correct, 8 with a wrong-motion action, seed
#    808, operators 8000-8999); none of their operators is in the demo or the held-out verdict suite;
# 3. analyse them with the single classifier (MediaPipe thresholds for the rendered hand, as the demo analyses);
# 4. pretrain the Siamese model on 300 simulated operators' actions from the simulator's motion
#    model (sim:300, nothing rendered, fresh fusion-like noise every epoch), then fine-tune it on the
#    same together with the fine-tuning suites' actions (their fused hands);
# 5. register three correct calibration sessions as a template and calibrate the threshold on the
#    other thirteen (`asmcheck eval score`), written to calibration.json beside the model.
# Results vary slightly from run to run (thread scheduling in training); docs/benchmarks.md gives the
# figures of the shipped model.
#
# STAGES=asmcheck/models/stages bash tools/make_demo_models.sh WORKDIR skips step 1, analyses with that stage
# classifier and packages the similarity model alone (about 80 minutes).
set -euo pipefail
WORK=${1:?usage: make_demo_models.sh WORKDIR}
HERE=$(cd "$(dirname "$0")/.." && pwd)
A="$HERE/.venv/bin/asmcheck"
STAGES=${STAGES:+$(cd "$STAGES" && pwd)}
mkdir -p "$WORK" && cd "$WORK"
K=(--set settings.keypoints.detection_confidence=0.3 --set settings.keypoints.presence_confidence=0.2 --set settings.keypoints.tracking_confidence=0.2)
sim() { [ -f "$1/session.json" ] || "$A" simulate "$1" --seed "$2" --operator "$3" --deviation "$4" --scale 0.5 --fps 10; }

if [ -z "$STAGES" ]; then
  for i in $(seq 0 11); do sim "s$i" $((40 + i)) "$i" none; done
  [ -f stages/manifest.json ] || "$A" train stages --sessions s0 s1 s2 s3 s4 s6 s7 s8 s9 s10 s11 s5 --mode group --out stages
  [ -f single/manifest.json ] || "$A" train stages --sessions s0 s1 s2 s3 s4 s6 s7 s8 s9 s10 s11 s5 --mode single --imgsz 96 --epochs 10 --out single
fi
G=(--set "settings.stages.models=\"${STAGES:-$WORK/single}\"")
analyze() { "$A" analyze "$1" --jobs 2 "${K[@]}" "${G[@]}" || [ $? -eq 1 ]; }  # a folder's exit code is 1 when a verdict is FAIL

for x in "ft-a 2 202" "ft-b 3 404"; do
  set -- $x
  "$A" simulate suite "$1" --per-mode "$2" --seed "$3" --operators 3000-3999 --jobs 2
  analyze "$1"
done
"$A" simulate suite cal --per-mode 8 --modes none,wrong-motion --seed 808 --operators 8000-8999 --jobs 2
analyze cal

[ -f base/model.json ] || "$A" train similarity --data sim:300 --epochs 15 --out base
[ -f model/model.json ] || "$A" train similarity --data sim:300 --data sessions:ft-a --data sessions:ft-b --init base --epochs 10 --out model
T=(--set "templates.dir=\"$WORK/cal-templates\"")
# cal/none-002's first action has its hand in 23% of its frame sets, under what a template needs
[ -d cal-templates ] || "$A" template add cal/none-000 cal/none-001 cal/none-003 --templates cal-templates "${K[@]}" "${G[@]}"
CAL=(cal/none-002 cal/none-00{4,5,6,7} cal/wrong-motion-00{0,1,2,3,4,5,6,7})
"$A" eval score --sessions "${CAL[@]}" --model model "${K[@]}" "${G[@]}" "${T[@]}" | tee evalscore.txt
python3 - "$WORK" <<'EOF'
import json, re, sys
from pathlib import Path
work = Path(sys.argv[1])
text = (work / "evalscore.txt").read_text()
m = re.search(r"^threshold: ([0-9.]+)\s+\(labelled: accuracy ([0-9.]+), ROC-AUC ([0-9.]+) over (\d+) scored actions\)", text, re.M)
th, acc, auc, n = float(m[1]), float(m[2]), float(m[3]), int(m[4])
how = "asmcheck eval score on 13 sessions no model saw (5 correct, 8 with a wrong-motion action; seed 808, operators 8000-8999) against a template of 3 other correct ones of that suite (tools/make_demo_models.sh)"
cal = {"threshold": th, "accuracy": acc, "roc_auc": auc, "actions": n, "how": how}
(work / "model" / "calibration.json").write_text(json.dumps(cal, indent=2) + "\n")
print(f"wrote {work / 'model' / 'calibration.json'}: threshold {th}")
EOF
# into the package: the similarity model as it is, the stage classifier's weights in float16 (half the size)
"$HERE/.venv/bin/python" "$HERE/tools/package_demo_models.py" "$WORK" "$HERE/asmcheck/models" ${STAGES:+--similarity-only}
