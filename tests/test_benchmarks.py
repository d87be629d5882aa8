"""The benchmark scripts run and write results files with the fields the README quotes (tiny settings)."""
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_latency_script_writes_its_fields(tmp_path):
    out = tmp_path / "latency.json"
    subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "latency.py"), "--networks", "cpu", "--batches", "1",
         "--dd-steps", "1", "20", "--cp-steps", "1", "2", "--min-calls", "2", "--min-seconds", "0", "--threads", "1",
         "--out", str(out)],
        check=True, capture_output=True, timeout=300,
    )
    result = json.loads(out.read_text())
    assert {"command", "date", "machine", "versions", "seeds"} <= set(result)
    for entry in result["entries"]:
        assert {"planner", "steps", "batch", "network", "ms_per_action", "forward_ms"} <= set(entry)
        assert entry["ms_per_action"] > 0
    assert {(e["planner"], e["steps"]) for e in result["entries"]} == {("dd", 1), ("dd", 20), ("cp", 1), ("cp", 2)}
    assert result["speedup_cp2_vs_dd20"]["cpu/batch1"] > 1
    assert result["cp2_over_limit"]["cpu/batch1"] > 0
    assert out.with_suffix(".png").exists()
