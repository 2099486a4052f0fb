"""LeRobot on-disk layouts as data: versions, path templates and metadata files.

A layout says where the data files live and which metadata files a version
keeps. Readers and writers look things up here instead of branching on
version strings all over the code.

>>> layout_for("v2.1").episodes_meta
'meta/episodes.jsonl'
>>> layout_for("v3.0").data_glob
'data/*/file-*.parquet'
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from advtok.errors import DatasetError


@dataclass(frozen=True)
class Layout:
    """One LeRobot codebase version and where it keeps things."""

    version: str
    data_path: str  # the default template; a dataset's own info.json wins
    data_glob: str  # how to find the data files whatever the template says
    episodes_meta: str  # file or folder of per-episode metadata


V2_0 = Layout("v2.0", data_path="data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
              data_glob="data/*/episode_*.parquet", episodes_meta="meta/episodes.jsonl")
V2_1 = replace(V2_0, version="v2.1")  # v2.0 with per-episode stats added (meta/episodes_stats.jsonl)
V3_0 = Layout("v3.0", data_path="data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
              data_glob="data/*/file-*.parquet", episodes_meta="meta/episodes")

LAYOUTS: dict[str, Layout] = {layout.version: layout for layout in (V2_0, V2_1, V3_0)}

INFO_PATH = "meta/info.json"
ADVTOK_META = "meta/advtok.json"  # lerobot drops unknown info.json keys, so ours lives apart
TOKENIZER_DIR = "meta/advtok_tokenizer"

# Columns advtok adds. The names are fixed so a trainer config never changes per dataset.
TOKENS_COLUMN = "action.tokens"
TOKEN_LEN_COLUMN = "action.token_len"
PAD_STEPS_COLUMN = "action.pad_steps"
ADDED_COLUMNS = (TOKENS_COLUMN, TOKEN_LEN_COLUMN, PAD_STEPS_COLUMN)


def layout_for(version: str | None, *, where: str = "meta/info.json") -> Layout:
    """The layout of a ``codebase_version`` string such as ``"v2.1"``."""
    if version in LAYOUTS:
        return LAYOUTS[version]
    raise DatasetError(
        f"{where}: codebase_version is {version!r}; expected one of {sorted(LAYOUTS)}. "
        "Convert the dataset with lerobot's converter, or fix codebase_version."
    )
