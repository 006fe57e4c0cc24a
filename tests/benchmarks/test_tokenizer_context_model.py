"""Round 10's context-model study (benchmarks/tokenizers/context_model.py): the model is causal, it learns a
dependence no per-place model can see, and the quick run writes its table."""

from __future__ import annotations

import math

import numpy as np
import torch

from benchmarks.tokenizers.context_model import StreamModel, code_length_bits, fit_stream_model
from benchmarks.tokenizers.entropy_bound import cross_entropy_bits


def test_each_code_is_predicted_from_the_codes_before_it_only() -> None:
    torch.manual_seed(0)
    model = StreamModel(alphabet=7, length=12, width=16, layers=1, heads=2).eval()
    codes = torch.randint(0, 7, (3, 12))
    other = codes.clone()
    other[:, 5] = (other[:, 5] + 1) % 7
    a, b = model(codes), model(other)
    assert torch.equal(a[:, :6], b[:, :6])  # logits of codes 0..5 see codes 0..4
    assert not torch.allclose(a[:, 6:], b[:, 6:])


def test_it_learns_a_dependence_the_per_place_models_cannot_see() -> None:
    # Every code repeats the one two places back: per place the codes are uniform (2 bits each), and the previous
    # code says nothing; the stream model should find all but the first two places free.
    rng = np.random.default_rng(0)
    first = rng.integers(0, 4, (2000, 2))
    codes = np.concatenate([first] * 4, axis=1)
    train, test = codes[:1500], codes[1500:]
    place = cross_entropy_bits(train, test, context=True)
    assert math.isclose(place, 16, rel_tol=0.02)
    model = fit_stream_model(train, alphabet=4, epochs=4)
    assert code_length_bits(model, torch.from_numpy(test)) < 5.0  # the first two places' 4 bits, and little more


def test_quick_run_writes_its_table(quick_study) -> None:
    result = quick_study("benchmarks.tokenizers.context_model", "tokenizer_context_model_quick")
    (point,) = result["points"]["robosuite"]
    assert point["step"] == 0.1 and point["codes"] == 181 and 0.01 < point["mae_norm"] < 0.02
    assert all(0 < b < point["codes"] * 11 for b in point["bits"].values())
    assert point["bits"]["per place, previous code"] < point["bits"]["memoryless per place"]


def test_within_segments_no_code_of_another_segment_reaches_a_prediction() -> None:
    torch.manual_seed(0)
    segments = np.repeat([0, 1, 2], 4)  # three DoFs of four codes
    model = StreamModel(alphabet=7, length=12, width=16, layers=1, heads=2, segments=segments).eval()
    codes = torch.randint(0, 7, (3, 12))
    other = codes.clone()
    other[:, 3] = (other[:, 3] + 1) % 7  # the last code of the first DoF
    a, b = model(codes), model(other)
    assert torch.equal(a[:, 4:], b[:, 4:])  # the second and third DoF never see it (nor through the input shift)
    other = codes.clone()
    other[:, 5] = (other[:, 5] + 1) % 7
    a, b = model(codes), model(other)
    assert torch.equal(a[:, :6], b[:, :6]) and torch.equal(a[:, 8:], b[:, 8:])
    assert not torch.allclose(a[:, 6:8], b[:, 6:8])  # the rest of its own DoF does
