#!/usr/bin/env bash
# Heavy test-only dependencies that cannot be plain pip extras (see the comments per step).
set -euo pipefail
# CPU torch: this exact version installs from a wheel on the machine's disk; others pull CUDA builds.
python -m pip install -q "torch==2.13.0"
