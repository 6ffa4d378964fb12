#!/usr/bin/env bash
# Regenerates the JSON files in bench/results/ that the pages in docs/results/ cite.
#
#   bash bench/results/refresh.sh         # every bench but the adaptation: about 40 minutes on 2 cores
#   bash bench/results/refresh.sh long    # also trainer eval of the shipped models (about 15 minutes)
#                                         # and the adaptation walk-through (about 50 minutes)
#
# Run it from any folder, with nothing else running on the machine (the figures are timings). DATA is where
# the datasets lie (default: ../shared/data beside the repository). The minutes in the comments are for
# 2 cores of an AMD EPYC; each command's JSON records the command, the commit and the machine.
set -euo pipefail

cd "$(dirname "$0")/../.."
PY=${PY:-.venv/bin/python}
DATA=${DATA:-../shared/data}
OUT=bench/results
LONG=${1:-}
if [[ -n $LONG && $LONG != long ]]; then
    echo "usage: bash bench/results/refresh.sh [long]" >&2
    exit 2
fi

step() {
    echo "== $(date +%H:%M:%S) $*" >&2
    "$@"
}

"$PY" -c 'import json; from bench.cells import machine; print(json.dumps(machine(), indent=2))' > "$OUT/machine.json"

# docs/results/filter.md: decode, checks and Kalman filter per frame (under 1 min)
step "$PY" -m bench.filter --frames 5000 --json "$OUT/filter.json"

# docs/results/model-call.md: one call per configuration, 20 configurations (about 6 min; the paper-size
# baseline alone takes 3)
step "$PY" -m bench.model_call --no-accuracy --repeats 50 --json "$OUT/model-call.json" --configs \
    "baseline" "best model, 100 DDIM" "four-block student (distilled" "edge default (two" "edge default, 1 thread" \
    "edge default, ONNX Runtime" "edge default, 4 tracks" "edge default, 8 tracks" "edge default, one model" \
    "edge default, 2 model" "edge default, backend auto" "one-block student"

# docs/results/pipeline.md: 1, 2, 4 and 8 people, 15 s each (about 3.5 min), then the one-block option at
# 8 people (about 1 min)
step "$PY" -m bench.pipeline --seconds 15 --tracks 1 2 4 8 --json "$OUT/pipeline.json"
step "$PY" -m bench.pipeline --seconds 15 --tracks 8 --checkpoint edge/assets/transfusion-cmu-1block.safetensors \
    --json "$OUT/pipeline-oneblock.json"

# docs/results/contention.md: 1 and 4 people, quiet and beside a busy loop, 5 s per row (about 2 min)
step "$PY" -m bench.contention --seconds 5 --tracks 1 4 --json "$OUT/contention.json"

# docs/results/soak.md: 3.5 min of 4 people coming and going, an attack every 45 s (about 4 min)
step "$PY" -m bench.soak --minutes 3.5 --attack-every 45 --json "$OUT/soak.json"

# docs/results/recording.md: three recordings of 30 s (about 2 min)
step "$PY" -m bench.recording --seconds 30 --json "$OUT/recording.json"

# docs/results/envelope.md: the safety net off and on, 5 min of bandai-eval each (about 12 min)
step "$PY" -m bench.safety_net --data "$DATA/bandai-eval/clips.npz" --minutes 5 --threads 1 \
    --json "$OUT/safety-net.json"

# docs/results/envelope.md: the online recalibration from half the radius, 2.5 min of CMU test clips (about 3 min)
step "$PY" -m bench.calibration --data "$DATA/cmu/clips.npz" --minutes 2.5 --scales 0.5 \
    --json "$OUT/calibration.json"

# docs/results/warmstart.md: the 3 longest CMU test clips, 3 s of predictions each (about 3 min)
step "$PY" -m bench.warmstart --data "$DATA/cmu/clips.npz" --clips 3 --max-seconds 3 --json "$OUT/warmstart.json"

# docs/results/generalisation.md: the two students on both labs, 200 windows each (about 2 min)
step "$PY" -m bench.generalisation --data "$DATA/cmu/clips.npz" --other "$DATA/bandai-eval/clips.npz" \
    --extra "$DATA/cmu-extra/clips.npz" --variants --fresh --max-windows 200 --eval-threads 2 \
    --checkpoints default=edge/assets/transfusion-cmu.safetensors --temperatures 0.8 \
    --json "$OUT/generalisation-default.json"
step "$PY" -m bench.generalisation --data "$DATA/cmu/clips.npz" --other "$DATA/bandai-eval/clips.npz" \
    --extra "$DATA/cmu-extra/clips.npz" --variants --fresh --max-windows 200 --eval-threads 2 \
    --checkpoints four-block=edge/assets/transfusion-cmu-4block.safetensors --temperatures 1.0 \
    --json "$OUT/generalisation-4block.json"

# docs/results/models.md: what the edge default publishes (trainer eval --stream: the windows in order through
# the envelope, its online recalibration and safety net learning), CMU test and bandai-eval (about 1 and 4 min)
STREAM=("${TRAINER:-.venv/bin/trainer}" eval --stream --samples 50 --seed 0 --threads 2 --no-progress)
step "${STREAM[@]}" --checkpoint edge/assets/transfusion-cmu.safetensors --data "$DATA/cmu/clips.npz" \
    --json "$OUT/models-default-cmu-stream.json"
step "${STREAM[@]}" --checkpoint edge/assets/transfusion-cmu.safetensors --data "$DATA/bandai-eval/clips.npz" \
    --max-windows 2000 --json "$OUT/models-default-bandai-stream.json"

# docs/results/planning.md: the client library's queries, 1 and 4 people (under 1 min); the separation distance
# at three levels on CMU test windows (about 5 min)
step "$PY" -m bench.client_queries --seconds 4 --json "$OUT/client-queries.json"
step "$PY" -m bench.separation --data "$DATA/cmu/clips.npz" --json "$OUT/separation.json"
step "$PY" -m bench.separation --live --seconds 150 --json "$OUT/separation-live.json"   # about 9 min

# docs/results/ros2-node.md: edge-ros2 beside edge-predict, 2 people, 60 s (about 2 min; needs python3 -m
# edge.ros2.setup first)
step "$PY" -m bench.ros2_node --seconds 60 --json "$OUT/ros2-node.json"

# docs/decisions/safety-net.md: the hypotheses' margin on both labs' validation windows (about 5 min)
step "$PY" -m bench.safety_margin --cmu "$DATA/cmu/clips.npz" --other "$DATA/bandai-eval/clips.npz" --threads 2 \
    --json "$OUT/decisions/safety-margin.json"

if [[ $LONG == long ]]; then
    EVAL=("${TRAINER:-.venv/bin/trainer}" eval --samples 50 --seed 0 --threads 1 --no-progress)
    # docs/results/models.md and envelope.md (about 2, 2, 9 and 1.5 min)
    step "${EVAL[@]}" --checkpoint edge/assets/transfusion-cmu.safetensors --data "$DATA/cmu/clips.npz" \
        --json "$OUT/models-default-cmu.json" --plots docs/results/figures
    cp docs/results/figures/{error_vs_horizon,envelope_vs_horizon,example_window}.png bench/figures/  # the same figures there
    step "${EVAL[@]}" --checkpoint edge/assets/transfusion-cmu-4block.safetensors --data "$DATA/cmu/clips.npz" \
        --json "$OUT/models-4block-cmu.json"
    step "${EVAL[@]}" --checkpoint edge/assets/transfusion-cmu.safetensors --data "$DATA/bandai-eval/clips.npz" \
        --max-windows 2000 --json "$OUT/models-default-bandai.json"
    step "${EVAL[@]}" --checkpoint edge/assets/transfusion-cmu.safetensors --data "$DATA/bandai-eval/clips.npz" \
        --subjects B2-feminine B2-masculine B2-normal B2-youthful --max-windows 400 --spread \
        --json "$OUT/envelope-default-bandai-b2.json"
    # docs/results/adaptation.md: record, import, fine-tune, distil, calibrate, compare, swap (about 50 min)
    step "$PY" -m bench.adaptation --cmu "$DATA/cmu/clips.npz" --work runs/adaptation --fresh \
        --json "$OUT/adaptation.json"
fi
echo "== $(date +%H:%M:%S) done: $OUT" >&2
