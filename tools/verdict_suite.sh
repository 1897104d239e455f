#!/usr/bin/env bash
# The held-out verdict measurement (docs/analysis.md, "Measuring verdicts"), with the shipped models and the demo's MediaPipe confidences for the rendered hand (otherwise default settings):
#
#   bash tools/verdict_suite.sh WORKDIR      (PER_MODE=10 JOBS=2 by default: 60 suite sessions, 3 template and 10 labelled ones)
#
# 1. render 5 correct sessions and register the first 3 that can be a template (k = 3: the actions' threshold
#    from their leave-one-out similarities, settings.score.false_alarm_rate);
# 2. render the suite (PER_MODE sessions of every deviation mode), analyse it, `asmcheck eval verdicts`;
# 3. render a labelled set (5 correct, 5 wrong-motion), choose the labelled threshold on it
#    (`asmcheck eval score`, both thresholds side by side), judge the suite again at that threshold.
# Seeds and operators (2000-2999, 4000-4999, 9000-9999) are none that made or calibrated the shipped models (operators 0-11,
# 3000-3999, 8000-8999) or the demo (30-38).
# Results: WORKDIR/verdicts-good-repetitions.txt, WORKDIR/score.txt, WORKDIR/verdicts-labelled.txt.
set -euo pipefail
WORK=${1:?usage: verdict_suite.sh WORKDIR}
PER_MODE=${PER_MODE:-10}
JOBS=${JOBS:-2}
HERE=$(cd "$(dirname "$0")/.." && pwd)
A="$HERE/.venv/bin/asmcheck"
M="$HERE/asmcheck/models"
S=(--set settings.keypoints.detection_confidence=0.3 --set settings.keypoints.presence_confidence=0.2 --set settings.keypoints.tracking_confidence=0.2
   --set "settings.stages.models=\"$M/stages\"" --set "settings.score.model=\"$M/similarity\"" --set "templates.dir=\"$WORK/templates\"")
# a folder's exit code is 1 when a verdict is FAIL: expected in a suite
analyze() { "$A" analyze "$@" --jobs "$JOBS" "${S[@]}" || [ $? -eq 1 ]; }

"$A" simulate suite "$WORK/template-sessions" --per-mode 5 --modes none --seed 101 --operators 2000-2999 --jobs "$JOBS"
analyze "$WORK/template-sessions"
GOOD=()  # the first three that can be a template (each action's hand fused in enough of its frame sets)
for s in "$WORK"/template-sessions/none-*/; do
  [ ${#GOOD[@]} -lt 3 ] || break
  if "$A" template add "$s" --templates "$WORK/template-check" --force "${S[@]}"; then GOOD+=("$s"); fi
done
[ ${#GOOD[@]} -eq 3 ] || { echo "fewer than three template sessions" >&2; exit 1; }
"$A" template add "${GOOD[@]}" --force "${S[@]}"

"$A" simulate suite "$WORK/suite" --per-mode "$PER_MODE" --seed 909 --operators 9000-9999 --jobs "$JOBS"
analyze "$WORK/suite"
"$A" eval verdicts --sessions "$WORK/suite" "${S[@]}" | tee "$WORK/verdicts-good-repetitions.txt"

"$A" simulate suite "$WORK/labelled" --per-mode 5 --modes none,wrong-motion --seed 303 --operators 4000-4999 --jobs "$JOBS"
analyze "$WORK/labelled"
"$A" eval score --sessions "$WORK"/labelled/*/ "${S[@]}" | tee "$WORK/score.txt"
T=$(sed -n 's/^threshold: \([0-9.e+-]*\) .*/\1/p' "$WORK/score.txt")
analyze "$WORK/suite" --set "settings.score.threshold=$T"  # a changed setting reruns only the steps it touches
"$A" eval verdicts --sessions "$WORK/suite" "${S[@]}" | tee "$WORK/verdicts-labelled.txt"
