"""Real Bridge data, an OmniSAT tokenizer fitted on it, a tiny offline text tokenizer and tiny real-architecture models.

Nothing comes from the Hub: the models are built from transformers configs with every size set (the config
defaults are the 8.5B Emu3) and dropout 0, the text tokenizer is a `tokenizers` WordLevel model holding Emu3's
special-token names.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from omnisat_train.core.records import CONTENT_HASH_KEY, FrameTokens, TokenizedEpisode
from omnisat_train.tokenizer.config import GroupConfig, preset
from omnisat_train.tokenizer.layout import ActionLayout
from omnisat_train.tokenizer.omnisat import OmniSATTokenizer

BRIDGE = Path(__file__).resolve().parents[1] / "data" / "bridge" / "bridge.npz"
CODEBOOK = 64  # tiny VQ codebook
HORIZON = 4  # action chunk length (steps) after each keyframe; Bridge episodes here have 10 steps
KEYFRAMES = (0, 3, 6)  # keyframes per episode: chunks [t, t + HORIZON) stay inside the 10 steps
EMU3_SPECIALS = [
    "<|extra_203|>",  # bos
    "<|extra_204|>",  # eos
    "<|extra_200|>",  # eol
    "<|extra_201|>",  # eof
    "<|image token|>",
    "<|image start|>",
    "<|image end|>",
]


# ------------------------------------------------------------------------------------------------- real data
@pytest.fixture(scope="session")
def bridge() -> dict:
    z = np.load(BRIDGE)
    ends = z["episode_ends"]
    episodes = np.split(z["action"], ends[:-1])
    frame_eps = [int(i) for i in z["frame_episodes"]]
    views = {name: np.split(z[name], len(frame_eps)) for name in z["view_names"]}
    return {
        "actions": episodes,  # 25 x [10, 7] float32
        "language": [str(s) for s in z["episode_language"]],
        "frame_episodes": frame_eps,
        "views": views,  # view name -> per frame-episode [10, 64, 64, 3] uint8
    }


def _fit(bridge: dict, steps: int, seed: int = 0) -> OmniSATTokenizer:
    config = preset(
        "tiny",
        chunk_len=HORIZON,
        num_levels=2,
        groups={"position": GroupConfig(32, 3), "rotation": GroupConfig(32, 3), "gripper": GroupConfig(8, 0)},
        bpe_vocab_size=160,
        steps=steps,
        batch_size=256,
        kmeans_init_chunks=256,
        bpe_train_chunks=500,
        val_fraction=0.0,
        seed=seed,
    )
    return OmniSATTokenizer.fit(
        bridge["actions"], ActionLayout.single_arm(7), config=config, embodiment="bridge", progress=False
    )


@pytest.fixture(scope="session")
def action_tokenizer(bridge) -> OmniSATTokenizer:
    """The real OmniSAT tokenizer, fitted (small, fast config) on the 25 Bridge episodes' actions."""
    return _fit(bridge, steps=10)


@pytest.fixture(scope="session")
def other_action_tokenizer(bridge) -> OmniSATTokenizer:
    """A second fit (different seed): same shape of vocabulary, different content hash."""
    return _fit(bridge, steps=2, seed=1)


# ------------------------------------------------------------------------------------------------- text tokenizer
def make_text_tokenizer(bridge: dict, codebook_size: int = CODEBOOK):
    """WordLevel tokenizer over the Bridge instructions + Emu3's image specials + visual tokens, digits split."""
    from tokenizers import AddedToken, Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    words = sorted({w for s in bridge["language"] for w in s.split()})
    base = ["<unk>", "<pad>", *list("0123456789*"), *words]
    tok = Tokenizer(models.WordLevel({w: i for i, w in enumerate(base)}, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Sequence(
        [pre_tokenizers.Whitespace(), pre_tokenizers.Digits(individual_digits=True)]
    )
    specials = EMU3_SPECIALS + [f"<|visual token {k:06d}|>" for k in range(codebook_size)]
    tok.add_special_tokens([AddedToken(t, special=True, normalized=False) for t in specials])
    return PreTrainedTokenizerFast(
        tokenizer_object=tok,
        unk_token="<unk>",
        pad_token="<pad>",
        bos_token="<|extra_203|>",
        eos_token="<|extra_204|>",
    )


@pytest.fixture
def text_tokenizer(bridge):
    """A fresh tokenizer per test (add_action_tokens extends it)."""
    return make_text_tokenizer(bridge)


# ------------------------------------------------------------------------------------------------- tiny models
def tiny_emu3(vocab_size: int, attn: str = "sdpa", seed: int = 0):
    from transformers import Emu3ForCausalLM, Emu3TextConfig

    torch.manual_seed(seed)
    config = Emu3TextConfig(
        vocab_size=vocab_size,
        hidden_size=64,
        intermediate_size=128,
        num_hidden_layers=2,
        num_attention_heads=4,
        num_key_value_heads=2,
        max_position_embeddings=2048,
        pad_token_id=1,
        bos_token_id=0,
        eos_token_id=0,
        attention_dropout=0.0,
        tie_word_embeddings=False,
    )
    config._attn_implementation = attn
    return Emu3ForCausalLM(config).eval()


def tiny_qwen2(vocab_size: int, attn: str = "sdpa", seed: int = 0, tie: bool = True):
    from transformers import Qwen2Config, Qwen2ForCausalLM

    torch.manual_seed(seed)
    config = Qwen2Config(
        vocab_size=vocab_size,
        hidden_size=64,
        intermediate_size=128,
        num_hidden_layers=2,
        num_attention_heads=4,
        num_key_value_heads=2,
        max_position_embeddings=2048,
        attention_dropout=0.0,
        use_sliding_window=False,
        tie_word_embeddings=tie,
        pad_token_id=1,
        bos_token_id=0,
        eos_token_id=0,
    )
    config._attn_implementation = attn
    return Qwen2ForCausalLM(config).eval()


@pytest.fixture(scope="session")
def vqvae():
    """Tiny Emu3VQVAE with Emu3's spatial factor 8 (4 levels): a 64x64 frame -> an 8x8 grid."""
    from transformers import Emu3VQVAE, Emu3VQVAEConfig

    torch.manual_seed(0)
    config = Emu3VQVAEConfig(
        codebook_size=CODEBOOK,
        embed_dim=4,
        latent_channels=4,
        base_channels=32,
        channel_multiplier=[1, 1, 1, 1],
        num_res_blocks=1,
        attn_resolutions=[],
        temporal_downsample_factor=2,
        hidden_size=32,
        num_attention_heads=1,
        attention_dropout=0.0,
    )
    return Emu3VQVAE(config).eval()


@pytest.fixture(scope="session")
def bridge_grids(bridge, vqvae) -> list[list[list[np.ndarray]]]:
    """VQ grids of the keyframes of every frame-episode: [episode][keyframe][view] -> [8, 8] int32."""
    from omnisat_train.core.vision import VQImageEncoder

    enc = VQImageEncoder(vqvae)
    names = list(bridge["views"])
    out = []
    for e in range(len(bridge["frame_episodes"])):
        images = np.stack([bridge["views"][n][e][t] for t in KEYFRAMES for n in names])
        grids = enc.encode(images)
        out.append([grids[i * len(names) : (i + 1) * len(names)] for i in range(len(KEYFRAMES))])
    return out


@pytest.fixture(scope="session")
def bridge_episodes(bridge, bridge_grids, action_tokenizer) -> list[TokenizedEpisode]:
    """The frame-episodes as TokenizedEpisode records (what the shard pipeline writes): real frames and actions."""
    tok = make_text_tokenizer(bridge)
    out = []
    for e, src in enumerate(bridge["frame_episodes"]):
        actions = bridge["actions"][src]
        chunks = np.stack([actions[t : t + HORIZON] for t in KEYFRAMES])
        ids = action_tokenizer.encode(chunks, "bridge")
        frames = [
            FrameTokens(views=bridge_grids[e][k], action_ids=np.asarray(ids[k], dtype=np.int32))
            for k in range(len(KEYFRAMES))
        ]
        out.append(
            TokenizedEpisode(
                episode_id=f"bridge-{src}",
                embodiment="bridge",
                instruction_ids=tok.encode(bridge["language"][src], add_special_tokens=False),
                frames=frames,
                actions=chunks,
                meta={CONTENT_HASH_KEY: action_tokenizer.content_hash, "fps": 5.0},
            )
        )
    return out
