"""Round 10 of issue 14: how much dependence is left in the default's symbols, measured by a causal transformer.

The ideal coders of rounds 3, 8 and 9 model each symbol by its stream place, alone or with the previous code. This
study fits a small causal transformer over the whole stream instead (each code predicted from every code before it
in the chunk) on the same training windows, and reports the held-out code length: what an arithmetic coder driven
by that model would spend, in bits and in 11-bit tokens. The gap to the per-place models is dependence between the
KLT components that a place and the previous code do not see (their magnitudes rising and falling together, one
DoF's motion telling of another's). A coder whose ids depended on the model's context could take it; BPE ids, whose
meaning a policy learns, cannot. It is what a policy's own decoder models when it predicts the ids one by one.

    python -m benchmarks.tokenizers.context_model           # robosuite, PUMA at steps 0.02 and 0.06 (~20 min)
    python -m benchmarks.tokenizers.context_model --quick   # robosuite, one step, ten batches
    python -m benchmarks.tokenizers.context_model --datasets puma --within-dof --out DIR   # attention within each DoF

Writes ``tokenizer_context_model.{json,md}`` to ``--out``.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from benchmarks.common import RunInfo
from benchmarks.tokenizers.entropy_bound import BITS_PER_TOKEN, cross_entropy_bits
from benchmarks.tokenizers.levers import _fit, coder_windows, family_config, finish_study

STEPS = (0.02, 0.06)
EPOCHS = 4
BATCH = 64


class StreamModel(nn.Module):
    """A causal transformer over a fixed-length code stream ``[B, S]``: logits of each code given those before it,
    or, with ``segments`` (``[S]`` ints, e.g. each code's DoF, each segment one contiguous run), given those before
    it in its own segment only."""

    def __init__(self, alphabet: int, length: int, width: int = 96, layers: int = 2, heads: int = 4,
                 segments: np.ndarray | None = None) -> None:  # fmt: skip
        super().__init__()
        self.bos = alphabet  # the first code (of the stream, or of each segment) is predicted from a start symbol
        self.embed = nn.Embedding(alphabet + 1, width)
        self.place = nn.Embedding(length, width)
        layer = nn.TransformerEncoderLayer(width, heads, 4 * width, dropout=0.1, batch_first=True, norm_first=True)
        self.blocks = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
        self.head = nn.Linear(width, alphabet)
        mask = nn.Transformer.generate_square_subsequent_mask(length)
        starts = torch.zeros(length, dtype=torch.bool)
        starts[0] = True
        if segments is not None:
            seg = torch.as_tensor(segments)
            mask = mask.masked_fill(seg[:, None] != seg[None, :], float("-inf"))
            starts[1:] = seg[1:] != seg[:-1]
        self.causal = segments is None
        self.register_buffer("mask", mask, persistent=False)
        self.register_buffer("starts", starts, persistent=False)

    def forward(self, codes: torch.Tensor) -> torch.Tensor:
        # Each code's input is the code before it; a segment's first code gets the start symbol instead, so no
        # code of another segment reaches it.
        inputs = torch.cat([codes[:, :1], codes[:, :-1]], 1).masked_fill(self.starts, self.bos)
        h = self.blocks(self.embed(inputs) + self.place.weight[None], mask=self.mask, is_causal=self.causal)
        return self.head(h)


@torch.no_grad()
def code_length_bits(model: StreamModel, codes: torch.Tensor) -> float:
    """Mean bits per row of ``codes`` under ``model`` (eval mode: no dropout)."""
    model.eval()
    nats = sum(F.cross_entropy(model(part).flatten(0, 1), part.flatten(), reduction="sum").item()
               for part in codes.split(256))  # fmt: skip
    model.train()
    return nats / len(codes) / math.log(2)


def fit_stream_model(train: np.ndarray, alphabet: int, epochs: int, max_batches: int | None = None,
                     seed: int = 0, segments: np.ndarray | None = None) -> StreamModel:  # fmt: skip
    """AdamW with a one-cycle schedule over ``epochs`` passes of ``train`` ``[M, S]`` codes in ``[0, alphabet)`` (at
    most ``max_batches`` batches); ``segments``: :class:`StreamModel`'s."""
    torch.manual_seed(seed)
    x = torch.from_numpy(train)
    model = StreamModel(alphabet, train.shape[1], segments=segments)
    total = epochs * (len(x) // BATCH) if max_batches is None else max_batches
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3, weight_decay=0.01)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=3e-3, total_steps=total)
    done = 0
    while done < total:
        for batch in x[torch.randperm(len(x))].split(BATCH)[: total - done]:
            loss = F.cross_entropy(model(batch).flatten(0, 1), batch.flatten())
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            done += 1
    return model


def context_point(data: dict, step: float, epochs: int, max_batches: int | None = None,
                  max_windows: int | None = None, within_dof: bool = False) -> dict[str, Any]:  # fmt: skip
    """At ``step``: the default family's held-out code length under the per-place models and the transformer, all
    fitted on the same training windows (the first ``max_windows`` of :func:`coder_windows`'s random pick);
    ``within_dof``: the transformer sees only the codes before it of its own DoF."""
    from benchmarks.tokenizers.positional import _ids_point

    emb = data["name"]
    tok = _fit(data, family_config(step))
    train = tok.encode_codes(coder_windows(data)[:max_windows], emb, clip=True)
    test = tok.encode_codes(data["test_chunks"], emb, clip=True)
    # Each code's DoF (the stream is DoF-major: one contiguous run per DoF).
    entries = tok._streams[emb].entries
    segments = np.unique([f"{g}/{j}" for g, j, _ in entries], return_inverse=True)[1] if within_dof else None
    label = "transformer within each DoF" if within_dof else "transformer over the stream"
    t0 = time.perf_counter()
    # The alphabet spans both splits, as the per-place models' smoothing does: a code training never had costs what
    # the model leaves it.
    model = fit_stream_model(train, int(max(train.max(), test.max())) + 1, epochs, max_batches, segments=segments)
    bits = {"memoryless per place": cross_entropy_bits(train, test, context=False),
            "per place, previous code": cross_entropy_bits(train, test, context=True),
            label: code_length_bits(model, torch.from_numpy(test)),
            f"{label}, on its training windows": code_length_bits(model, torch.from_numpy(train[:2048]))}  # fmt: skip
    best_place = min(bits["memoryless per place"], bits["per place, previous code"])
    return {"step": step, "mae_norm": _ids_point(data, tok)["mae_norm"], "codes": train.shape[1],
            "train_windows": len(train), "fit_s": round(time.perf_counter() - t0, 1), "bits": bits,
            "saved_bits_per_code": (best_place - bits[label]) / train.shape[1]}  # fmt: skip


def _table(result: dict[str, Any]) -> str:
    models = next((list(p["bits"]) for points in result["points"].values() for p in points), [])
    out = ["Held-out code length of the default family's symbols (bits per chunk; tokens = bits / 11), per model:", "",
           "| dataset | step | MAE | codes | " + " | ".join(models) + " | saved per code vs per place |",
           "|---|---|---|---|" + "---|" * (len(models) + 1)]  # fmt: skip
    for ds, points in result["points"].items():
        for p in points:
            b = p["bits"]
            cells = [f"{b[k]:.0f} ({b[k] / BITS_PER_TOKEN:.1f})" for k in b]
            out.append(f"| {ds} | {p['step']:g} | {p['mae_norm']:.3g} | {p['codes']} | " + " | ".join(cells)
                       + f" | {p['saved_bits_per_code']:.3f} |")  # fmt: skip
    return "\n".join(out)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    from benchmarks.tokenizers.data import study_parser, study_splits

    p = study_parser("context_model", __doc__, "robosuite,puma", "robosuite only, one step, 10 batches")
    p.add_argument("--max-windows", type=int, default=None, help="fit every model on at most this many training "
                   "windows (long streams: attention's cost grows with their square)")  # fmt: skip
    p.add_argument("--within-dof", action="store_true", help="the transformer sees only its own DoF's codes (is the "
                   "dependence within a DoF's components or across DoFs?)")  # fmt: skip
    a = p.parse_args(argv)
    info, t0 = RunInfo.start(), time.perf_counter()
    points: dict[str, list[dict[str, Any]]] = {}
    for ds, data in study_splits(a):
        points[ds] = []
        for step in (0.1,) if a.quick else STEPS:
            points[ds].append(context_point(data, step, EPOCHS, 10 if a.quick else None, a.max_windows,
                                            a.within_dof))
            print(points[ds][-1], flush=True)
    fields = {"epochs": EPOCHS, "batch": BATCH, "points": points}
    return finish_study(a, "tokenizer_context_model", info, t0, fields, _table)


if __name__ == "__main__":
    main()
