#!/bin/bash
# held-out evaluation of the full-action agents on one world: $1 = scenario dir name
set -e
W=$1
M=$(ls models/full/mppo_full_b10_s?.zip | paste -sd, -)
.venv/bin/wsl-gym benchmark --scenario scenarios/$W --trials 3 --budgets 10,40 --window 300 \
  --policies supervised,adaptive-window,ss-positives,adaptive-window+ss-positives --civ-rows-on-disk --out results/full-$W
.venv/bin/wsl-gym benchmark --scenario scenarios/$W --trials 3 --budgets 10,40 --window 300 \
  --policies $M --civ-rows-on-disk --out results/full-$W
.venv/bin/wsl-gym compare --results results/full-$W --models models/full/mppo_full_b10_s?.zip --budgets 10,40
.venv/bin/wsl-gym diagnose --results results/full-$W --scenario scenarios/$W
