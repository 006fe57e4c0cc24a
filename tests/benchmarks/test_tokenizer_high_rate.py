"""The high-rate study (round 10): its arithmetic on constructed curves, then on the results the repository holds."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from benchmarks.common import RESULTS
from benchmarks.tokenizers import high_rate as hr


def _curve(a: float, active: float, maes: list[float]) -> dict[str, dict[str, float]]:
    """Points of a coder that spends ``a`` tokens at MAE 1 and ``active`` bits more per halving of the error."""
    return {f"{m:g}": {"mae_norm": m, "tokens": a + active / hr.BITS_PER_TOKEN * math.log2(1 / m)} for m in maes}


def _fast(vpt_at: dict[float, float], values: int = 210) -> list[dict]:
    return [{"dataset": "robosuite", "method": f"FAST s{i} v2048", "horizon": 30, "values_per_token": v,
             "tokens_mean": values / v, "mae_norm": m} for i, (m, v) in enumerate(vpt_at.items())]  # fmt: skip


def test_active_values_and_bits_to_save_on_constructed_curves() -> None:
    maes = [0.04, 0.03, 0.02, 0.01, 0.005, 0.004]  # every matched error a point: log-log interpolation is exact there
    bpe, memoryless, prev = _curve(-60, 210, maes), _curve(-68, 180, maes), _curve(-71, 180, maes)
    per_step = {k: {hr.DEFAULT: bpe[k], hr.IDEAL[0]: memoryless[k], hr.IDEAL[1]: prev[k]} for k in bpe}
    # FAST: 9 / 6 / 4 / 3 values per token at 3e-2 / 2e-2 / 1e-2 / 5e-3 (210 values a chunk), 12 at 4e-2
    rows = hr.dataset_rows("robosuite", per_step, _fast({0.04: 12.0, 0.03: 9.0, 0.02: 6.0, 0.01: 4.0, 0.005: 3.0}))
    assert [r["mae"] for r in rows] == [3e-2, 2e-2, 1e-2, 5e-3]
    for r in rows:
        assert r["values"] == 210 and r["ideal_coder"] == hr.IDEAL[1]
        assert r["active_values"] == pytest.approx(180)
        ideal = -71 + 180 / hr.BITS_PER_TOKEN * math.log2(1 / r["mae"])
        assert r["ideal_tokens"] == pytest.approx(ideal)
        assert r["allowed_tokens"] == pytest.approx(r["fast_tokens"] / 1.5)
        save = hr.BITS_PER_TOKEN * (ideal - r["fast_tokens"] / 1.5) / 180
        assert r["save_bits_per_active_value"] == pytest.approx(save)
        assert r["context_bits_per_active_value"] == pytest.approx(3 * hr.BITS_PER_TOKEN / 180)
    # FAST at 3e-2: 210 / 9 = 23.3 tokens; the ideal coder spends 11.8: it reaches 1.5x with room to spare.
    assert rows[0]["save_bits_per_active_value"] < 0 and "reaches it" in hr.verdict(rows[0])
    # At 1e-2: FAST 52.5 tokens, 1.5x allows 35, the ideal coder spends 37.7: 0.17 bits per value short.
    assert 0 < rows[2]["save_bits_per_active_value"] < hr.SPACE_FILLING_BITS
    assert "vector quantizer" in hr.verdict(rows[2])
    # At 5e-3: FAST 70 tokens, 1.5x allows 46.7, the ideal coder spends 54.1: 0.45 bits per value short.
    assert rows[-1]["save_bits_per_active_value"] > hr.SPACE_FILLING_BITS
    assert "beyond any quantizer" in hr.verdict(rows[-1])
    assert pytest.approx(0.2546, abs=1e-4) == hr.SPACE_FILLING_BITS  # 1.53 dB


def test_an_error_beyond_either_front_gives_no_row() -> None:
    c = _curve(-40, 200, [0.03, 0.005])
    per_step = {k: {hr.DEFAULT: c[k], hr.IDEAL[0]: c[k], hr.IDEAL[1]: c[k]} for k in c}
    rows = hr.dataset_rows("robosuite", per_step, _fast({0.015: 5.0, 0.04: 8.0}))
    assert [r["mae"] for r in rows] == [3e-2, 2e-2]  # FAST's front ends at 1.5e-2


def test_on_the_results_the_repository_holds(tmp_path: Path) -> None:
    out = hr.main(["--out", str(tmp_path)])
    assert {p.name for p in tmp_path.iterdir()} == {"tokenizer_high_rate.json", "tokenizer_high_rate.md"}
    rows = {(r["dataset"], r["mae"]): r for r in out["rows"]}
    assert {r["values"] for r in out["rows"] if r["dataset"] == "puma"} == {180}
    # What docs/tokenizer.md (round 10) says of them: robosuite's target is an ideal coder's to take; at the fine
    # end of PUMA and Adroit 1.5x needs more per value than any quantizer can add, and the context bought little.
    assert rows[("robosuite", 1e-2)]["save_bits_per_active_value"] < 0
    for ds in ("puma", "adroit_door"):
        for mae in (1e-2, 5e-3):
            r = rows[(ds, mae)]
            assert r["save_bits_per_active_value"] > hr.SPACE_FILLING_BITS
            assert r["active_values"] > 0.9 * r["values"]  # high rate: every value of the chunk pays per halving
            assert r["context_bits_per_active_value"] < 0.1
    assert json.loads((tmp_path / "tokenizer_high_rate.json").read_text())["rows"] == out["rows"]


def test_a_quick_positional_run_is_refused(tmp_path: Path) -> None:
    (tmp_path / "tokenizers.json").write_text((RESULTS / "tokenizers.json").read_text())
    quick = {**json.loads((RESULTS / "tokenizer_positional.json").read_text()), "quick": True}
    (tmp_path / "tokenizer_positional.json").write_text(json.dumps(quick))
    with pytest.raises(SystemExit, match="--quick run"):
        hr.main(["--results", str(tmp_path), "--out", str(tmp_path / "out")])
