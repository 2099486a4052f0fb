#!/usr/bin/env bash
# Heavy test-only dependencies that cannot be plain pip extras: lerobot 0.4.4 and the torch stack
# under it, for the real-loader tests in tests/test_lerobot_loader.py (which skip when this is absent).
# Idempotent: when everything is already installed at the right versions it exits in about a second.
#
# Why not `pip install lerobot`: lerobot 0.4.4 pins torch<2.11 and torchvision<0.26. Neither is on
# this machine's disk and PyPI only has multi-GB CUDA builds of them, and its other pins (wandb,
# rerun, pynput, cmake, ...) are for robots, not for reading datasets. So lerobot goes in with
# --no-deps and we install only what its dataset code imports (NOTES section 4).
#
# The torchvision trap: lerobot imports torchvision at module level (lerobot/datasets/utils.py does
# `from torchvision import transforms`, video_utils.py does `import torchvision`), even though the
# dataset-loading path only *uses* it for image features (ToTensor), the torchvision video backend
# and the optional image augmentations - none of which a parquet-only dataset touches. Options:
#   1. torch==2.13.0 (the 183 MB CPU wheel on disk) + PyPI torchvision 0.28: torchvision's ops
#      library is a CUDA build linked against CUDA torch and fails to load beside CPU torch
#      ("operator torchvision::nms does not exist"), so `import lerobot.datasets...` fails.
#   2. torch==2.13.0 + a fake/stub torchvision module: smallest, but it is a stand-in that
#      transformers (issue 5's tests share this env) would detect as a real torchvision and try to
#      use, and it makes the "real loader" tests less real. Rejected.
#   3. The matched pair torch==2.14.1 + torchvision==0.29.1, both on this machine's disk: a CUDA
#      build (about 5.5 GB installed, about 80 s from local disk) that imports and runs on the CPU,
#      with torchvision's ops registered for real. Chosen: no fakes, one torch for the whole test
#      env (issue 5's transformers tests use this same torch), and it is only paid once per machine.
# lerobot itself never sees a torch it was not tested with on its data path: its dataset code uses
# only torch tensors and torch.utils.data, which are stable across these versions.
set -euo pipefail

PY=${PYTHON:-python}
TORCH=2.14.1
TORCHVISION=0.29.1
LEROBOT=0.4.4

# issue 5 (tests/test_verify_model.py): transformers for the tiny Qwen2 verifier; 5.18.0 accepts the huggingface-hub 1.x that datasets 4 needs. Before the early exit below, so it is never skipped.
"$PY" -c 'import importlib.metadata as m; assert m.version("transformers") == "5.18.0"' 2>/dev/null || "$PY" -m pip install -q --disable-pip-version-check "torch==$TORCH" "transformers==5.18.0"

if "$PY" - "$TORCH" "$TORCHVISION" "$LEROBOT" <<'PYCHECK' 2>/dev/null; then
import sys
from importlib.metadata import version
torch_v, tv_v, lr_v = sys.argv[1:4]
assert version("torch").split("+")[0] == torch_v
assert version("torchvision").split("+")[0] == tv_v
assert version("lerobot") == lr_v
import numpy
assert tuple(int(p) for p in numpy.__version__.split(".")[:2]) < (2, 4)
for mod in ("datasets", "accelerate", "av", "jsonlines", "draccus", "deepdiff", "einops", "serial"):
    __import__(mod)
try:  # datasets 4 needs huggingface-hub < 2; transformers >= 5.19 needs >= 2 (see below)
    tf = version("transformers")
except Exception:
    tf = None
if tf is not None:
    assert tuple(int(p) for p in tf.split(".")[:2]) < (5, 19), tf
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # the import the tests need
PYCHECK
  echo "install-heavy: torch $TORCH, torchvision $TORCHVISION, lerobot $LEROBOT already installed"
  exit 0
fi

pip_install() {  # pip's own failure still fails the script (pipefail); only its noise is filtered
  "$PY" -m pip install -q --disable-pip-version-check "$@" 2>&1 \
    | { grep -v -e "^WARNING: Location" -e "Running pip as the 'root' user" || true; }
}

echo "install-heavy: installing torch $TORCH + torchvision $TORCHVISION (from local disk), lerobot $LEROBOT"
# Both wheels lie on this machine's disk; pip finds them through its configured local index.
pip_install "torch==$TORCH" "torchvision==$TORCHVISION"
# lerobot's dataset code imports these; numpy>=2.4 breaks lerobot's save_episode (lerobot#3343).
# The torch pins keep pip from swapping torch while resolving the others. datasets 4 caps
# huggingface-hub below 2.0, so a transformers in this env must be one that accepts hub 1.x
# (transformers 5.18.0 does, and lies on this disk; 5.19+ need hub >= 2).
extra=()
if "$PY" -c "import importlib.metadata as m; m.version('transformers')" >/dev/null 2>&1; then
  extra=("transformers>=4.57,<5.19")  # keep a transformers that shares huggingface-hub 1.x with datasets 4
fi
pip_install "torch==$TORCH" "torchvision==$TORCHVISION" \
  "datasets>=4,<5" accelerate "av>=15,<16" "numpy<2.4" jsonlines "pyarrow>=14" "${extra[@]}"
pip_install --no-deps "lerobot==$LEROBOT"
# lerobot.processor (its pipeline and ActionTokenizerProcessorStep, tests/test_export_autoprocessor.py and
# tests/test_trainer_step.py) imports these through its teleoperator and motor modules; lerobot's own pins.
pip_install "draccus==0.10.0" "deepdiff>=7.0.1,<9" "einops>=0.8,<0.9" "pyserial>=3.5,<4"
"$PY" -c "from lerobot.datasets.lerobot_dataset import LeRobotDataset; import torch, torchvision; print('install-heavy: ok, torch', torch.__version__, 'torchvision', torchvision.__version__)"
