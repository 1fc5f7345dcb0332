#!/usr/bin/env bash
# Regenerate the sample recordings (deterministic: fixed seeds). Run from the repository root:
#   bash recordings/regenerate.sh
set -euo pipefail
PY=${PY:-.venv/bin/python}
# Main demo scan: librealsense ROS1 layout, 36 views, 640x480, 1 mm depth, colour, realistic noise.
"$PY" -m capture.synth blob -o recordings/sample_turntable.bag --views 36 --size 640x480 \
    --noise realistic --depth-unit 0.001 --seed 1
# Harder, smaller scan: ROS2 mcap, compressedDepth PNG, a pole occluding the object, no colour.
"$PY" -m capture.synth rounded-box -o recordings/sample_occluder.mcap --views 24 --size 320x240 \
    --noise realistic --depth-unit 0.001 --occluder --no-color --compressed-depth --seed 2
