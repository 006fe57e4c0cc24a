"""Round 9's study (benchmarks/tokenizers/positional.py): the quick run on the bundled robosuite slice writes its
tables, the place coder keeps the default's error in fewer tokens, and the ideal coders bound it."""

from __future__ import annotations


def test_quick_run_writes_its_tables(quick_study):
    result = quick_study("benchmarks.tokenizers.positional", "tokenizer_positional_quick")
    for step, p in result["points"]["robosuite"].items():
        base, place = p["default family"], p["place coder"]
        assert {v["mae_norm"] for v in p.values()} == {base["mae_norm"]}, step  # the same codes: the same error
        assert place["tokens"] < base["tokens"] and place["words"] > 0, step
        # A coder whose model knows the place and the previous symbol does no better than that model's entropy
        # (within 3%: its longer words can use what the model misses), and better than the memoryless one's here.
        bound = p["ideal: per place, previous code"]["tokens"]
        assert 0.97 * bound < place["tokens"] < p["ideal: memoryless per place"]["tokens"], step
    timed = result["points"]["robosuite"]["0.1"]
    assert timed["place coder"]["encode_chunks_per_s"] > 0 and timed["default family"]["decode_chunks_per_s"] > 0
