#!/usr/bin/env bash
# The main job: set everything up, then run `hil run` on the shipped default config.
# Extra arguments go to `hil run`, e.g. scripts/run.sh --set speed_factor=0.3
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/bootstrap.sh
exec .venv/bin/hil run --config configs/default.toml "$@"
