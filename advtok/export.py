"""What makes an exported pi-fast folder load with transformers' ``AutoProcessor`` as it is.

``advtok.pifast.export_reference`` writes the reference layout
(``processor_config.json`` + ``tokenizer.json``); ``add_processor_files`` then
adds, in the same temporary folder:

- ``processing_advtok_fast.py``, advtok's own processor module (it needs only
  numpy, scipy, tokenizers and transformers), and the ``auto_map`` entry in
  ``processor_config.json`` that names it. Without them ``AutoProcessor``
  quietly returns a bare tokenizer;
- ``bpe_tokenizer/`` holding the tokenizer, the layout transformers 5.x loads
  a processor's ``bpe_tokenizer`` from (its root-folder fallback is deprecated);
- ``tokenizer_config.json`` beside the root ``tokenizer.json``, which
  transformers 4.x loads, with ``clean_up_tokenization_spaces`` off (on, 4.x
  corrupts some decodes).

Nothing here imports transformers; the files are plain JSON and one source file.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

MODULE = "processing_advtok_fast"
CLASS = "UniversalActionProcessor"
SUBFOLDER = "bpe_tokenizer"

_TOKENIZER_CONFIG = {
    "tokenizer_class": "PreTrainedTokenizerFast",
    "processor_class": CLASS,
    "clean_up_tokenization_spaces": False,
    "added_tokens_decoder": {},
    "model_max_length": 1000000000000000019884624838656,
}


def add_processor_files(folder: Path) -> None:
    """Make a reference-layout folder (config + tokenizer.json) loadable by ``AutoProcessor``."""
    folder = Path(folder)
    config_path = folder / "processor_config.json"
    cfg = json.loads(config_path.read_text(encoding="utf-8"))
    cfg["auto_map"] = {"AutoProcessor": f"{MODULE}.{CLASS}"}
    cfg["processor_class"] = CLASS
    config_path.write_text(json.dumps(cfg, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    shutil.copyfile(Path(__file__).with_name(f"{MODULE}.py"), folder / f"{MODULE}.py")
    text = json.dumps(_TOKENIZER_CONFIG, indent=2) + "\n"
    sub = folder / SUBFOLDER
    sub.mkdir(exist_ok=True)
    for where in (folder, sub):
        (where / "tokenizer_config.json").write_text(text, encoding="utf-8")
    shutil.copyfile(folder / "tokenizer.json", sub / "tokenizer.json")
