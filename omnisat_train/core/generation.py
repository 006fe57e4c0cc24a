"""From generated tokens back to actions: constrained decoding of one action packet, then a relaxed decode.

Inside a packet (after ``<|action start|>``, before ``<|action end|>``) only action ids and ``<|action end|>`` may
be generated, so every generated id is an action id by construction. With ``structured=True`` the packet follows
the tokenizer's :class:`~omnisat_train.tokenizer.grammar.PacketGrammar` as well: at each stream position only the
ids whose symbols fit there, and ``<|action end|>`` exactly when the packet is complete, so every closed packet
decodes strictly (what a deployed policy wants; leave it off to measure how often the model itself gets the
structure right). The packet's ids go through the action tokenizer's relaxed decode (``strict=False``), which always
returns a chunk plus a validity flag; a packet that hit the token limit without ``<|action end|>`` is flagged invalid
too. Nothing here returns a silent all-zero chunk.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn
from transformers import LogitsProcessor

from omnisat_train.core.vocab import ActionVocab
from omnisat_train.tokenizer.base import ActionTokenizer, DecodeResult
from omnisat_train.tokenizer.grammar import PacketGrammar


class ActionPacketLogitsProcessor(LogitsProcessor):
    """Inside an action packet, mask every logit except the action ids and ``<|action end|>``.

    A row is inside a packet when its last ``<|action start|>`` comes after its last ``<|action end|>``. Outside
    packets the logits are left alone. With ``max_packet_tokens`` the end token is forced once a packet holds that
    many action ids.
    """

    def __init__(
        self, vocab: ActionVocab, max_packet_tokens: int | None = None, grammar: PacketGrammar | None = None
    ) -> None:
        self.vocab = vocab
        self.max_packet_tokens = max_packet_tokens
        if grammar is not None and grammar.allowed.shape[1] > vocab.size:
            raise ValueError(f"grammar over {grammar.allowed.shape[1]} ids, the action vocab has {vocab.size}")
        self.grammar = grammar
        self._grammar_t: torch.Tensor | None = None
        self._state: tuple[torch.Tensor, torch.Tensor] | None = None  # (ids read so far, their positions)

    def __call__(self, input_ids: torch.LongTensor, scores: torch.FloatTensor) -> torch.FloatTensor:
        v = self.vocab
        pos = torch.arange(input_ids.shape[1], device=input_ids.device)
        last_start = torch.where(input_ids == v.action_start_id, pos, -1).max(-1).values
        last_end = torch.where(input_ids == v.action_end_id, pos, -1).max(-1).values
        inside = last_start > last_end
        if not inside.any():
            return scores
        if self.grammar is not None:
            allowed = self._grammar_allowed(input_ids, last_start, scores.shape[-1])
        else:
            allowed = torch.zeros(scores.shape[-1], dtype=torch.bool, device=scores.device)
            allowed[v.first_id : v.first_id + v.size] = True
            allowed[v.action_end_id] = True
        masked = scores.masked_fill(~allowed, float("-inf"))
        if self.max_packet_tokens is not None:
            full = inside & (input_ids.shape[1] - 1 - last_start >= self.max_packet_tokens)
            if full.any():
                only_end = torch.full_like(scores, float("-inf"))
                only_end[:, v.action_end_id] = 0.0
                masked = torch.where(full[:, None], only_end, masked)
        return torch.where(inside[:, None], masked, scores)

    def _grammar_allowed(self, input_ids: torch.Tensor, last_start: torch.Tensor, width: int) -> torch.Tensor:
        """``[B, width]``: per row, the ids that fit the packet's next stream position (end only once complete)."""
        v, g = self.vocab, self.grammar
        if self._grammar_t is None or self._grammar_t.device != input_ids.device:
            self._grammar_t = torch.as_tensor(g.next_position, device=input_ids.device)
        table = self._grammar_t
        p = self._positions(input_ids, last_start, table)
        allowed = torch.zeros(len(input_ids), width, dtype=torch.bool, device=input_ids.device)
        live = p >= 0
        allowed[:, v.first_id : v.first_id + table.shape[1]] = (table[p.clamp(min=0)] >= 0) & live[:, None]
        # A complete packet may only close; so may one that left the grammar (forced ids): its decode flags it.
        allowed[:, v.action_end_id] = (p == g.length) | ~live
        return allowed

    def _positions(self, input_ids: torch.Tensor, last_start: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
        """``[B]`` stream position of each row's packet (-1: left the grammar), read token by token through the
        grammar's automaton. Generation appends one id per call, so the last call's positions are advanced by the
        new ids; any other input (a new prompt batch) is read from its earliest ``<|action start|>``."""
        v = self.vocab
        n = input_ids.shape[1]
        prev = self._state
        if prev is not None and prev[0].shape[0] == len(input_ids) and prev[0].shape[1] <= n and torch.equal(
            prev[0], input_ids[:, : prev[0].shape[1]]
        ):
            col, p = prev[0].shape[1], prev[1]
        else:
            opened = last_start[last_start >= 0]  # rows without a packet need no reading
            col = int(opened.min()) if len(opened) else n
            p = torch.full((len(input_ids),), -1, dtype=torch.long, device=input_ids.device)
        for c in range(col, n):
            tok = input_ids[:, c]
            local = tok - v.first_id
            is_action = (local >= 0) & (local < table.shape[1])
            step = table[p.clamp(min=0), local.clamp(0, table.shape[1] - 1)]
            p = torch.where(is_action, torch.where(p >= 0, step, p), p)
            p = torch.where(tok == v.action_start_id, torch.zeros_like(p), p)
        self._state = (input_ids.clone(), p)
        return p


@dataclass
class ActionPrediction:
    """Decoded actions of one generated packet per prompt."""

    actions: np.ndarray
    """``[B, horizon, D]`` float32 in the embodiment's original units."""
    valid: np.ndarray
    """``[B]`` bool: the packet was closed by ``<|action end|>`` and decoded without repair."""
    action_ids: list[list[int]]
    """Per prompt, the generated action-tokenizer ids (local ids, end token excluded)."""
    repairs: list[str] = field(default_factory=list)
    """Per prompt, what was wrong ("" when valid)."""


def _as_prompt_batch(prompt_ids: torch.Tensor | np.ndarray, vocab: ActionVocab) -> torch.Tensor:
    ids = torch.as_tensor(np.asarray(prompt_ids) if not isinstance(prompt_ids, torch.Tensor) else prompt_ids)
    if ids.ndim == 1:
        ids = ids[None]
    if ids.ndim != 2 or ids.shape[1] == 0:
        raise ValueError(f"prompt_ids must be [L] or [B, L] with L > 0, got shape {tuple(ids.shape)}")
    ids = ids.long()
    # A prompt ends with <|action start|>; add it when the caller stopped at the observation.
    if (ids[:, -1] != vocab.action_start_id).any():
        if (ids[:, -1] == vocab.action_start_id).any():
            raise ValueError("some prompts end with <|action start|> and some do not")
        ids = torch.cat([ids, torch.full((len(ids), 1), vocab.action_start_id)], dim=1)
    return ids


@torch.no_grad()
def predict_actions(
    model: nn.Module,
    prompt_ids: torch.Tensor | np.ndarray,
    action_vocab: ActionVocab,
    action_tokenizer: ActionTokenizer,
    embodiment: str,
    horizon: int,
    *,
    max_new_tokens: int = 256,
    do_sample: bool = False,
    structured: bool = False,
    **generate_kwargs: object,
) -> ActionPrediction:
    """Generate one action packet after each prompt and decode it into a ``[horizon, D]`` chunk.

    Args:
        model: the causal LM with the action vocab (:func:`~omnisat_train.core.vocab.add_action_tokens`).
        prompt_ids: ``[L]`` or ``[B, L]`` model ids, e.g. :meth:`SampleBuilder.prompt`; ``<|action start|>`` is
            appended when missing. Rows of a batch have the same length (no padding).
        action_vocab: the model's :class:`ActionVocab`; checked against ``action_tokenizer``.
        action_tokenizer: decodes the packet (relaxed decode, ``strict=False``).
        embodiment: which embodiment's layout and normalization to decode with.
        horizon: chunk length T in steps.
        max_new_tokens: packet length limit; a packet still open then is decoded but flagged invalid.
        structured: follow the tokenizer's packet grammar (``action_tokenizer.packet_grammar(embodiment,
            horizon)``): every packet closed within ``max_new_tokens`` is well formed and decodes strictly.
    """
    action_vocab.check_tokenizer(action_tokenizer)
    action_vocab.embodiment_index(embodiment)
    grammar = None
    if structured:
        if not hasattr(action_tokenizer, "packet_grammar"):
            raise TypeError(f"{type(action_tokenizer).__name__} has no packet_grammar: use structured=False")
        grammar = action_tokenizer.packet_grammar(embodiment, horizon)
    device = next(model.parameters()).device
    ids = _as_prompt_batch(prompt_ids, action_vocab).to(device)
    out = model.generate(
        input_ids=ids,
        attention_mask=torch.ones_like(ids),
        logits_processor=[ActionPacketLogitsProcessor(action_vocab, grammar=grammar)],
        max_new_tokens=max_new_tokens,
        eos_token_id=action_vocab.action_end_id,
        pad_token_id=action_vocab.action_end_id,
        do_sample=do_sample,
        **generate_kwargs,
    )
    generated = out[:, ids.shape[1] :].cpu().numpy()

    local_ids, closed = [], []
    for row in generated:
        ends = np.flatnonzero(row == action_vocab.action_end_id)
        closed.append(len(ends) > 0)
        packet = row[: ends[0]] if len(ends) else row
        local_ids.append(action_vocab.to_local_ids(packet).tolist())

    decoded = action_tokenizer.decode(local_ids, horizon, embodiment, strict=False)
    if not isinstance(decoded, DecodeResult):
        raise TypeError(f"{type(action_tokenizer).__name__}.decode(strict=False) must return a DecodeResult")
    valid = np.asarray(decoded.valid, dtype=bool) & np.asarray(closed)
    repairs = list(decoded.repairs) if decoded.repairs else [""] * len(local_ids)
    for i, ok in enumerate(closed):
        if not ok:
            note = f"no <|action end|> within {max_new_tokens} tokens"
            repairs[i] = f"{repairs[i]}; {note}" if repairs[i] else note
    actions = np.asarray(decoded.actions, dtype=np.float32)
    if actions.shape[:2] != (len(local_ids), horizon):
        raise RuntimeError(
            f"decode returned shape {actions.shape}, expected ({len(local_ids)}, {horizon}, D)"
        )
    return ActionPrediction(actions=actions, valid=valid, action_ids=local_ids, repairs=repairs)
