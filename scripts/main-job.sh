#!/usr/bin/env bash
# The main job on the embedded default: simulate the procedural mine (cached), run the Explorer
# pipeline offline with the oracle segmenter, and score it against the simulator's ground truth.
# Everything lands in runs/<timestamp>/.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=.venv/bin
MINE=runs/cache/procedural-seed0-40s
OUT=runs/$(date +%Y%m%d-%H%M%S)
if [ ! -f "$MINE/ground_truth.json" ]; then
  echo "== simulating the procedural mine (seed 0, 40 s) into $MINE"
  rm -rf "$MINE"
  $BIN/explorer sim --world procedural --seed 0 --duration 40 --out "$MINE"
else
  echo "== reusing the simulated mine in $MINE"
fi
echo "== explorer run (oracle segmenter: the simulator's masks degraded like CLIPSeg; see docs/models.md for the real model)"
$BIN/explorer run --input "$MINE" --out "$OUT"
echo "== explorer evaluate"
$BIN/explorer evaluate --run "$OUT" --truth "$MINE/ground_truth.json"
echo "== outputs in $OUT: handover.msgpack/.json, map.pcd, semantic_map.pcd, stats.json, metrics.json, plots/"
