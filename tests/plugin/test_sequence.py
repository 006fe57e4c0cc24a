"""The interleaved sample builder on real Bridge episodes (VQ grids of real frames, OmniSAT ids of real actions)."""

import dataclasses

import numpy as np
import pytest

from omnisat_train.core.records import CONTENT_HASH_KEY, FrameTokens, TokenizedEpisode, TokenType
from omnisat_train.core.sequence import SampleBuilder, SampleConfig, Targets
from omnisat_train.core.vision import ImageLayout
from omnisat_train.core.vocab import ActionVocabMismatchError, add_action_tokens

from .conftest import CODEBOOK, tiny_emu3


@pytest.fixture
def parts(text_tokenizer, action_tokenizer):
    vocab = add_action_tokens(tiny_emu3(len(text_tokenizer)), action_tokenizer, text_tokenizer)
    layout = ImageLayout.from_tokenizer(text_tokenizer, codebook_size=CODEBOOK)
    bos = text_tokenizer.bos_token_id
    return vocab, layout, bos, text_tokenizer


def test_layout_of_a_sample(parts, bridge_episodes):
    vocab, layout, bos, tok = parts
    ep = bridge_episodes[0]
    (s,) = SampleBuilder(vocab, layout, SampleConfig(bos_id=bos)).build(ep)

    # Reference: the sample written out token by token from its definition.
    expected = [bos, *ep.instruction_ids.tolist(), vocab.embodiment_tag_id("bridge")]
    for f in ep.frames:
        for g in f.views:
            expected += layout.view_tokens(g)[0].tolist()
        expected += [vocab.action_start_id, *(vocab.first_id + f.action_ids).tolist(), vocab.action_end_id]
    assert s.input_ids.tolist() == expected
    assert len(s) == len(s.token_type) == len(s.embodiment_id) == len(s.vis_target) == len(s.act_target)
    # The text part decodes back to the instruction.
    n = 1 + len(ep.instruction_ids)
    assert tok.decode(s.input_ids[1:n]) == "put cup from counter or drying rack into sink"
    assert (s.token_type[1:n] == TokenType.TEXT).all()

    # Targets: every VQ code; every action id plus each packet's end; nothing else.
    assert s.vis_target.tolist() == (s.token_type == TokenType.VISUAL).tolist()
    is_act = (s.token_type == TokenType.ACTION) | (s.input_ids == vocab.action_end_id)
    assert s.act_target.tolist() == is_act.tolist()
    assert not (s.vis_target & s.act_target).any()
    n_codes = sum(g.size for f in ep.frames for g in f.views)
    n_act = sum(len(f.action_ids) + 1 for f in ep.frames)
    assert s.vis_target.sum() == n_codes and s.act_target.sum() == n_act
    assert (s.embodiment_id == 0).all() and s.frames == (0, 3) and s.content_hash == vocab.content_hash
    # The action ids in the packets are the tokenizer's ids of the real chunks.
    act_local = vocab.to_local_ids(s.input_ids[s.token_type == TokenType.ACTION])
    assert act_local.tolist() == np.concatenate([f.action_ids for f in ep.frames]).tolist()


def test_windows_hold_whole_frames(parts, bridge_episodes):
    vocab, layout, bos, _ = parts
    ep = bridge_episodes[1]
    builder = SampleBuilder(vocab, layout, SampleConfig(bos_id=bos))
    (full,) = builder.build(ep)
    prefix = 1 + len(ep.instruction_ids) + 1
    frame_lens = [len(builder.frame(f)[0]) for f in ep.frames]
    assert len(full) == prefix + sum(frame_lens)

    # Room for two frames but not three: windows [0, 2) and [2, 3), each with the prefix repeated.
    cfg = SampleConfig(bos_id=bos, max_length=prefix + frame_lens[0] + frame_lens[1])
    windows = SampleBuilder(vocab, layout, cfg).build(ep)
    assert [w.frames for w in windows] == [(0, 2), (2, 3)]
    assert all(len(w) <= cfg.max_length for w in windows)
    for w in windows:
        np.testing.assert_array_equal(w.input_ids[:prefix], full.input_ids[:prefix])
    body = np.concatenate([w.input_ids[prefix:] for w in windows])
    np.testing.assert_array_equal(body, full.input_ids[prefix:])  # every frame exactly once, in order

    one = SampleBuilder(vocab, layout, SampleConfig(bos_id=bos, max_frames=1)).build(ep)
    assert [w.frames for w in one] == [(0, 1), (1, 2), (2, 3)]
    with pytest.raises(ValueError, match="frame 0"):
        SampleBuilder(vocab, layout, SampleConfig(bos_id=bos, max_length=prefix + frame_lens[0] - 1)).build(
            ep
        )


def test_targets_per_embodiment(parts, bridge_episodes):
    vocab, layout, bos, _ = parts
    cfg = SampleConfig(bos_id=bos, targets={"bridge": Targets(vision=False)})
    (s,) = SampleBuilder(vocab, layout, cfg).build(bridge_episodes[0])
    assert not s.vis_target.any() and s.act_target.sum() > 0
    with pytest.raises(KeyError, match="panda"):
        SampleBuilder(vocab, layout, SampleConfig(targets={"panda": Targets()}))
    with pytest.raises(ValueError, match="both losses off"):
        SampleBuilder(vocab, layout, SampleConfig(targets={"bridge": Targets(False, False)}))


def test_frames_without_image_or_actions(parts, bridge_episodes):
    vocab, layout, bos, _ = parts
    src = bridge_episodes[0]
    ep = dataclasses.replace(
        src,
        frames=[
            FrameTokens(views=[], action_ids=src.frames[0].action_ids),  # no camera
            FrameTokens(views=src.frames[1].views, action_ids=np.zeros(0, np.int32)),  # video only
        ],
        actions=None,
    )
    (s,) = SampleBuilder(vocab, layout, SampleConfig(bos_id=bos)).build(ep)
    prefix = 1 + len(ep.instruction_ids) + 1
    assert s.input_ids[prefix] == vocab.action_start_id
    assert s.input_ids[-1] == layout.image_end_id and (s.input_ids == vocab.action_start_id).sum() == 1


def test_content_hash_is_checked(parts, bridge_episodes, other_action_tokenizer):
    vocab, layout, bos, _ = parts
    builder = SampleBuilder(vocab, layout, SampleConfig(bos_id=bos))
    src = bridge_episodes[0]
    foreign = dataclasses.replace(src, meta={CONTENT_HASH_KEY: other_action_tokenizer.content_hash})
    with pytest.raises(ActionVocabMismatchError, match="tokenizer"):
        builder.build(foreign)
    with pytest.raises(ActionVocabMismatchError, match="missing"):
        builder.build(dataclasses.replace(src, meta={}))
    assert SampleBuilder(vocab, layout, SampleConfig(require_content_hash=False)).build(
        dataclasses.replace(src, meta={})
    )
    with pytest.raises(KeyError, match="unknown_robot"):
        builder.build(
            TokenizedEpisode("x", "unknown_robot", [], [], meta={CONTENT_HASH_KEY: vocab.content_hash})
        )


def test_prompt_ends_with_action_start(parts, bridge_episodes):
    vocab, layout, bos, _ = parts
    builder = SampleBuilder(vocab, layout, SampleConfig(bos_id=bos))
    ep = bridge_episodes[2]
    (s,) = builder.build(ep)
    prompt = builder.prompt(ep.instruction_ids, "bridge", ep.frames[1].views, history=ep.frames[:1])
    # The prompt is the training sample cut right after the second frame's <|action start|>.
    starts = np.flatnonzero(s.input_ids == vocab.action_start_id)
    np.testing.assert_array_equal(prompt, s.input_ids[: starts[1] + 1])
