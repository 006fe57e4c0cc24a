"""Round 9's study (benchmarks/tokenizers/positional.py): the quick run on the bundled robosuite slice writes its
tables, the place coder keeps the default's error in fewer tokens, and the ideal coders bound it."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def test_quick_run_writes_its_tables(tmp_path):
    cmd = [sys.executable, "-m", "benchmarks.tokenizers.positional", "--quick", "--root", str(REPO / "tests" / "data"),
           "--out", str(tmp_path)]  # fmt: skip
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert {p.name for p in tmp_path.iterdir()} == {"tokenizer_positional_quick.json", "tokenizer_positional_quick.md"}
    result = json.loads((tmp_path / "tokenizer_positional_quick.json").read_text())
    for step, p in result["points"]["robosuite"].items():
        base, place = p["default family"], p["place coder"]
        assert {v["mae_norm"] for v in p.values()} == {base["mae_norm"]}, step  # the same codes: the same error
        assert place["tokens"] < base["tokens"] and place["words"] > 0, step
        # A coder knowing only the place does no better than the memoryless model's entropy (within 3%: its longer
        # words can use what the model misses).
        assert place["tokens"] > 0.97 * p["ideal: memoryless per place"]["tokens"], step
    timed = result["points"]["robosuite"]["0.1"]
    assert timed["place coder"]["encode_chunks_per_s"] > 0 and timed["default family"]["decode_chunks_per_s"] > 0
