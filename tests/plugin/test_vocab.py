"""add_action_tokens / ActionVocab on a tiny Emu3ForCausalLM (untied head) and a tiny Qwen2 (tied, padded vocab)."""

import json

import numpy as np
import pytest
import torch
from transformers import Emu3ForCausalLM, PreTrainedTokenizerFast

from omnisat_train.core.vocab import (
    ACTION_END,
    ACTION_START,
    ACTION_VOCAB_FILE,
    ActionVocab,
    ActionVocabMismatchError,
    add_action_tokens,
)

from .conftest import make_text_tokenizer, tiny_emu3, tiny_qwen2


def test_emu3_rows_appended_after_a_full_vocab(text_tokenizer, action_tokenizer):
    n_text = len(text_tokenizer)
    model = tiny_emu3(vocab_size=n_text)  # like Emu3: every row already used by the text tokenizer
    old_emb = model.get_input_embeddings().weight.detach().clone()
    old_head = model.get_output_embeddings().weight.detach().clone()

    vocab = add_action_tokens(model, action_tokenizer, text_tokenizer, pad_to_multiple_of=64)

    assert vocab.first_id == n_text and vocab.size == action_tokenizer.vocab_size == 160
    assert vocab.action_start_id == n_text + 160 and vocab.action_end_id == n_text + 161
    assert vocab.embodiments == ("bridge",) and vocab.embodiment_tag_ids == (n_text + 162,)
    assert vocab.vocab_size % 64 == 0 and vocab.vocab_size - 64 < vocab.num_used <= vocab.vocab_size
    emb, head = model.get_input_embeddings().weight, model.get_output_embeddings().weight
    assert emb.shape == head.shape == (vocab.vocab_size, 64) and model.config.vocab_size == vocab.vocab_size
    assert emb.data_ptr() != head.data_ptr()
    # Old rows untouched; every new row is the mean of the old rows of its own matrix.
    torch.testing.assert_close(emb[:n_text], old_emb, rtol=0, atol=0)
    torch.testing.assert_close(head[:n_text], old_head, rtol=0, atol=0)
    torch.testing.assert_close(emb[n_text:], old_emb.mean(0).expand(vocab.vocab_size - n_text, -1))
    torch.testing.assert_close(head[n_text:], old_head.mean(0).expand(vocab.vocab_size - n_text, -1))
    # Tokenizer ids == model ids for every new token.
    names = vocab.token_strings()
    assert text_tokenizer.convert_tokens_to_ids(names) == list(range(vocab.first_id, vocab.num_used))
    assert text_tokenizer.convert_tokens_to_ids([ACTION_START, ACTION_END]) == [
        vocab.action_start_id,
        vocab.action_end_id,
    ]
    ids = text_tokenizer.encode(f"put {ACTION_START}<|action 000007|>{ACTION_END}", add_special_tokens=False)
    assert ids[1:] == [vocab.action_start_id, vocab.first_id + 7, vocab.action_end_id]
    # The resized model still runs (use_cache=False: training forward).
    out = model(input_ids=torch.tensor([[2, vocab.action_start_id, vocab.first_id + 3]]), use_cache=False)
    assert out.logits.shape == (1, 3, vocab.vocab_size)


def test_qwen2_tied_head_and_tokenizer_shorter_than_the_matrix(text_tokenizer, action_tokenizer):
    n_text = len(text_tokenizer)
    model = tiny_qwen2(vocab_size=n_text + 37, tie=True)  # Qwen2-like: the matrix has unused rows
    vocab = add_action_tokens(model, action_tokenizer, text_tokenizer, pad_to_multiple_of=None, init="normal")
    assert vocab.first_id == n_text + 37 and vocab.vocab_size == vocab.num_used
    emb, head = model.get_input_embeddings().weight, model.get_output_embeddings().weight
    assert emb.data_ptr() == head.data_ptr() and emb.shape[0] == vocab.vocab_size
    # "normal": fresh N(0, initializer_range^2) rows, not the mean.
    new = emb[vocab.first_id :].detach()
    assert abs(new.std().item() - model.config.initializer_range) < 0.003
    assert new.std(0).min() > 0
    # Fillers keep tokenizer ids equal to model ids.
    assert len(text_tokenizer) == vocab.num_used
    assert text_tokenizer.convert_tokens_to_ids([ACTION_START]) == [vocab.action_start_id]


def test_no_embodiment_tags(text_tokenizer, action_tokenizer):
    model = tiny_emu3(vocab_size=len(text_tokenizer))
    vocab = add_action_tokens(model, action_tokenizer, embodiment_tags=False)
    assert vocab.embodiment_tag_ids == () and vocab.num_new == vocab.size + 2
    assert vocab.embodiment_tag_id("bridge") is None


def test_save_load_round_trip(tmp_path, text_tokenizer, action_tokenizer):
    model = tiny_emu3(vocab_size=len(text_tokenizer))
    vocab = add_action_tokens(model, action_tokenizer, text_tokenizer)
    model.save_pretrained(tmp_path)
    vocab.save_pretrained(tmp_path)
    text_tokenizer.save_pretrained(tmp_path)
    action_tokenizer.save_pretrained(tmp_path / "action_tokenizer")
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []  # no temp leftovers

    loaded_model = Emu3ForCausalLM.from_pretrained(tmp_path)
    from omnisat_train.tokenizer.registry import load_action_tokenizer

    loaded_tok = load_action_tokenizer(tmp_path / "action_tokenizer")
    loaded = ActionVocab.from_pretrained(tmp_path, action_tokenizer=loaded_tok, model=loaded_model)
    assert loaded == vocab
    assert (
        json.loads((tmp_path / ACTION_VOCAB_FILE).read_text())["content_hash"]
        == action_tokenizer.content_hash
    )
    reloaded_text = PreTrainedTokenizerFast.from_pretrained(tmp_path)
    assert reloaded_text.convert_tokens_to_ids(vocab.token_strings()) == list(
        range(vocab.first_id, vocab.num_used)
    )
    torch.testing.assert_close(
        loaded_model.get_output_embeddings().weight, model.get_output_embeddings().weight, rtol=0, atol=0
    )


def test_mismatched_action_tokenizer_is_a_clear_error(
    tmp_path, text_tokenizer, action_tokenizer, other_action_tokenizer
):
    assert other_action_tokenizer.content_hash != action_tokenizer.content_hash
    model = tiny_emu3(vocab_size=len(text_tokenizer))
    add_action_tokens(model, action_tokenizer).save_pretrained(tmp_path)
    with pytest.raises(ActionVocabMismatchError, match="content_hash"):
        ActionVocab.from_pretrained(tmp_path, action_tokenizer=other_action_tokenizer)
    # ... and a model that was never resized does not pass as one that was.
    with pytest.raises(ActionVocabMismatchError, match="rows"):
        ActionVocab.from_pretrained(
            tmp_path, action_tokenizer=action_tokenizer, model=tiny_emu3(len(text_tokenizer))
        )
    with pytest.raises(FileNotFoundError, match=ACTION_VOCAB_FILE):
        ActionVocab.from_pretrained(tmp_path / "elsewhere")


def test_bad_inputs(bridge, text_tokenizer, action_tokenizer):
    model = tiny_emu3(vocab_size=len(text_tokenizer))
    add_action_tokens(model, action_tokenizer, text_tokenizer)
    with pytest.raises(ValueError, match="applied twice"):
        add_action_tokens(tiny_emu3(vocab_size=len(text_tokenizer)), action_tokenizer, text_tokenizer)
    with pytest.raises(ValueError, match="do not belong together"):
        add_action_tokens(tiny_emu3(vocab_size=10), action_tokenizer, make_text_tokenizer(bridge))
    with pytest.raises(ValueError, match="init"):
        add_action_tokens(tiny_emu3(vocab_size=len(text_tokenizer)), action_tokenizer, init="zeros")


def test_id_mapping(text_tokenizer, action_tokenizer):
    vocab = add_action_tokens(tiny_emu3(vocab_size=len(text_tokenizer)), action_tokenizer)
    local = np.array([0, 5, vocab.size - 1])
    model_ids = vocab.to_model_ids(local)
    assert model_ids.tolist() == [vocab.first_id, vocab.first_id + 5, vocab.first_id + vocab.size - 1]
    assert vocab.to_local_ids(model_ids).tolist() == local.tolist()
    with pytest.raises(ValueError, match="outside"):
        vocab.to_model_ids([vocab.size])
    with pytest.raises(ValueError, match="not an action id"):
        vocab.to_local_ids([vocab.action_end_id])
    with pytest.raises(KeyError, match="panda"):
        vocab.embodiment_index("panda")
