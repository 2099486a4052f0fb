"""The C library's cross-checks again, on a build with AddressSanitizer and UndefinedBehaviorSanitizer.

The test compiles ``advtok/_native.c`` with ``-fsanitize=address,undefined`` into a temporary
library and runs ``tests/test_native.py`` and the run-heavy BPE tests in a fresh interpreter that
loads it (``ADVTOK_NATIVE_LIB``), with libasan preloaded as ASan requires. Any out-of-bounds access,
use after free, signed overflow or misaligned access aborts that run, and the test fails with its
report. Leak detection is off: the interpreter itself keeps memory until exit.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _sanitized_build(tmp_path: Path) -> tuple[Path, str]:
    gcc = shutil.which("gcc")
    if gcc is None:
        pytest.skip("gcc is not installed: no sanitizer build")
    asan = subprocess.run([gcc, "-print-file-name=libasan.so"], capture_output=True, text=True).stdout.strip()
    if not os.path.isabs(asan) or not os.path.exists(asan):
        pytest.skip("gcc has no libasan (install libasan for the sanitizer build)")
    lib = tmp_path / "_native_asan.so"
    proc = subprocess.run([gcc, "-std=c99", "-O1", "-g", "-fno-omit-frame-pointer", "-fsanitize=address,undefined",
                           "-fno-sanitize-recover=all", "-shared", "-fPIC", str(ROOT / "advtok" / "_native.c"),
                           "-o", str(lib), "-lm"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    return lib, asan


def test_cross_checks_run_clean_under_asan_and_ubsan(tmp_path):
    lib, asan = _sanitized_build(tmp_path)
    logs_dir = tmp_path / "logs"
    logs_dir.mkdir()
    env = dict(os.environ, ADVTOK_NATIVE="1", ADVTOK_NATIVE_LIB=str(lib), LD_PRELOAD=asan,
               # pytest captures fd 2, and an abort loses it: the sanitizers write their reports to files
               ASAN_OPTIONS=f"detect_leaks=0:abort_on_error=1:log_path={logs_dir / 'asan'}",
               UBSAN_OPTIONS=f"halt_on_error=1:print_stacktrace=1:log_path={logs_dir / 'ubsan'}")
    probe = "import advtok._native as n, sys; sys.exit(0 if n.lib is not None and n.lib._name == sys.argv[1] else 1)"
    assert subprocess.run([sys.executable, "-c", probe, str(lib)], env=env).returncode == 0, "the build did not load"
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider",
                           "tests/test_native.py", "tests/test_bpe.py", "-k",
                           "not real_dataset and not fresh_process and not word_split and not encode_matches_hf_encode"],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=1800)
    logs = "".join(p.read_text(errors="replace")[:4000] for p in sorted(logs_dir.iterdir()))
    assert proc.returncode == 0 and not logs, logs + proc.stdout[-3000:] + proc.stderr[-2000:]
    assert " passed" in proc.stdout
