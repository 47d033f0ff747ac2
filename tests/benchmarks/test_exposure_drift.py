"""benchmarks/exposure_drift.py: runs end to end and measures what auto-exposure is for."""

import importlib.util
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_exposure_drift_report(tmp_path: Path) -> None:
    spec = importlib.util.spec_from_file_location("exposure_drift",
                                                  ROOT / "benchmarks" / "exposure_drift.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    report = module.main(["--rooms", "6", "--size", "32", "--out", str(tmp_path)])
    assert json.loads((tmp_path / "exposure_drift.json").read_text()) == report
    assert "| 5 | auto_exposure |" in (tmp_path / "exposure_drift.md").read_text()
    auto, additive = (report["results"][k]["5"] for k in ("auto_exposure", "no_auto_exposure"))
    # Without auto-exposure added lights brighten the image; with it the drift is small.
    assert additive["stops0_bias"] > 0.2
    assert abs(auto["stops0_bias"]) < 0.5 * additive["stops0_bias"]
