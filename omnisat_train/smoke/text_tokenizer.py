"""A small Emu3-shaped text tokenizer trained offline on a dataset's instructions (smoke runs, tests; no Hub).

The real model uses the BAAI Emu3 tokenizer (Qwen byte-level BPE + image specials + 32,768 visual tokens). For a
CPU smoke run the same *shape* is built from scratch with ``tokenizers``: byte-level BPE (every string encodes,
nothing maps to unk), digits split one per token (Emu3 writes an image's ``"h*w"`` size as single digits), the Emu3
special-token names, and ``<|visual token NNNNNN|>`` ids contiguous after the text vocabulary, so
:meth:`omnisat_train.core.vision.ImageLayout.from_tokenizer` reads it like the real one.
"""

from __future__ import annotations

from collections.abc import Iterable

from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers

#: Emu3's names: pad/eos-like, bos, eos, and the image-layout specials (eol = extra_200, eof = extra_201).
PAD, BOS, EOS = "<|endoftext|>", "<|extra_203|>", "<|extra_204|>"
IMAGE_SPECIALS = ("<|image start|>", "<|image token|>", "<|image end|>", "<|extra_200|>", "<|extra_201|>")
VISUAL_TOKEN = "<|visual token {:06d}|>"


def train_instruction_tokenizer(
    texts: Iterable[str], *, vocab_size: int = 512, codebook_size: int | None = None, min_frequency: int = 1
):
    """Byte-level BPE on ``texts`` wrapped as a ``PreTrainedTokenizerFast``; visual tokens appended when
    ``codebook_size`` is given. Deterministic for the same texts and settings."""
    from transformers import PreTrainedTokenizerFast

    texts = [t for t in texts if t]
    if not texts:
        raise ValueError("train_instruction_tokenizer: no non-empty instruction to train on")
    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.Sequence(
        [pre_tokenizers.Digits(individual_digits=True), pre_tokenizers.ByteLevel(add_prefix_space=False)]
    )
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        min_frequency=min_frequency,
        special_tokens=[PAD, BOS, EOS, *IMAGE_SPECIALS],
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tok.train_from_iterator(texts, trainer)
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, bos_token=BOS, eos_token=EOS, pad_token=PAD)
    if codebook_size:
        # Plain added tokens (not "special"): they must survive decode(skip_special_tokens=True) like Emu3's.
        fast.add_tokens([VISUAL_TOKEN.format(i) for i in range(codebook_size)])
    return fast
