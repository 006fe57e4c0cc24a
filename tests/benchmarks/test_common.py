"""What every benchmark writes (benchmarks/common.py): result files replaced whole, and the run's metadata."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

# benchmarks/ is not an installed package: import it from the repository root, as `python -m benchmarks.X` does.
SCRIPT = """
import json, sys
from pathlib import Path
from benchmarks.common import RunInfo, pyplot, save_figure, write_results

out = Path(sys.argv[1])
info = RunInfo.start()
write_results(out, "demo", {"value": 1, **info.metadata()}, "| a |\\n|---|")
write_results(out, "demo", {"value": 2, **info.metadata()}, "| b |\\n|---|\\n")
write_results(out, "records", [{"x": 1}], "table")
fig, ax = pyplot().subplots()
ax.plot([0, 1], [1, 0])
save_figure(fig, out / "demo.png", dpi=50)
print(json.dumps(pyplot().get_fignums()))
"""


def test_write_results_replaces_files_and_records_metadata(tmp_path):
    out = tmp_path / "nested" / "results"
    env = {**os.environ, "MPLBACKEND": "Agg"}
    proc = subprocess.run([sys.executable, "-c", SCRIPT, str(out)], cwd=REPO, capture_output=True, text=True,
                          timeout=300, env=env)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads(proc.stdout) == []  # save_figure closed the figure

    # The second write replaced the first whole; no temp file is left beside the results.
    assert sorted(p.name for p in out.iterdir()) == [
        "demo.json",
        "demo.md",
        "demo.png",
        "records.json",
        "records.md",
    ]
    result = json.loads((out / "demo.json").read_text())
    assert result["value"] == 2 and (out / "demo.md").read_text() == "| b |\n|---|\n"
    assert json.loads((out / "records.json").read_text()) == [{"x": 1}]
    assert (out / "records.md").read_text() == "table\n"
    assert (out / "demo.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    assert re.fullmatch("[0-9a-f]{40}|", result["code"]["commit"])  # empty outside a git checkout
    assert isinstance(result["code"]["modified"], list)
    machine = result["machine"]
    assert machine.keys() >= {
        "cpus",
        "processor",
        "python",
        "torch",
        "load_average_start",
        "load_average_end",
    }
    assert machine["cpus"] == os.cpu_count() and machine["python"] == ".".join(map(str, sys.version_info[:3]))
    assert result["timestamp"].endswith("+00:00")
