#!/usr/bin/env bash
# The main job (`make run`): `explorer demo` (explorer/mainjob/). It simulates the embedded
# default mine (procedural, seed 0, 40 s; cached in runs/cache/), runs the Explorer's processes
# (`explorer serve`: handover, map, perceive) and an Inspector (`inspector listen`) as separate
# processes with their own Zenoh sessions on loopback, hands over and plans, then scores the
# received bundle against the ground truth. Everything lands in runs/<timestamp>/.
# Extra arguments go to `explorer demo` (e.g. --segmenter clipseg --model DIR; --help).
set -euo pipefail
cd "$(dirname "$0")/.."
exec .venv/bin/explorer demo "$@"
