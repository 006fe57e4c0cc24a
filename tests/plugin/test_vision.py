"""Emu3 image layout from integer grids, and the Emu3VQVAE adapter on real Bridge frames."""

import numpy as np
import pytest
import torch
from transformers import Emu3VQVAE

from omnisat_train.core.records import TokenType
from omnisat_train.core.vision import EMU3_CODEBOOK_SIZE, ImageLayout, VQImageEncoder, vq_encode

from .conftest import CODEBOOK


def emu3_image_string(grid: np.ndarray) -> str:
    """Emu3's own construction (emu3/mllm/processing_emu3.py): boi + "h*w" + img + rows joined by eol + eol + eof + eoi."""
    h, w = grid.shape
    rows = ["".join(f"<|visual token {c:06d}|>" for c in row) for row in grid.tolist()]
    return (
        "<|image start|>"
        + f"{h}*{w}"
        + "<|image token|>"
        + "<|extra_200|>".join(rows)
        + "<|extra_200|><|extra_201|><|image end|>"
    )


@pytest.fixture
def layout(text_tokenizer) -> ImageLayout:
    return ImageLayout.from_tokenizer(text_tokenizer, codebook_size=CODEBOOK)


@pytest.mark.parametrize("shape", [(3, 5), (12, 10), (1, 1)])
def test_view_tokens_equal_emu3_string_layout(text_tokenizer, layout, shape):
    grid = np.random.default_rng(0).integers(0, CODEBOOK, size=shape).astype(np.int32)
    ids, types = layout.view_tokens(grid)
    assert ids.tolist() == text_tokenizer.encode(emu3_image_string(grid), add_special_tokens=False)
    h, w = shape
    assert len(ids) == layout.num_view_tokens(h, w) == h * (w + 1) + len(f"{h}*{w}") + 4
    assert (types == TokenType.VISUAL).sum() == h * w
    assert (types == TokenType.TEXT).sum() == len(f"{h}*{w}")
    assert ids[types == TokenType.VISUAL].tolist() == (grid.reshape(-1) + layout.visual_offset).tolist()
    np.testing.assert_array_equal(layout.parse_view(ids), grid)


def test_frames_with_several_views_and_without_image(layout):
    a, b = np.zeros((2, 3), np.int32), np.full((4, 2), 7, np.int32)
    ids, types = layout.frame_tokens([a, b])
    ia, _ = layout.view_tokens(a)
    ib, _ = layout.view_tokens(b)
    assert ids.tolist() == ia.tolist() + ib.tolist() and len(types) == len(ids)
    assert layout.num_frame_tokens([(2, 3), (4, 2)]) == len(ids)
    empty_ids, empty_types = layout.frame_tokens([])
    assert empty_ids.size == 0 and empty_types.size == 0


def test_emu3_constants():
    lay = ImageLayout.emu3()
    # The visual tokens are the last 32,768 ids of Emu3's 184,622.
    assert lay.visual_offset + EMU3_CODEBOOK_SIZE == 184622
    ids, _ = lay.view_tokens(np.array([[0, 32767]], np.int32))
    assert ids.tolist() == [151852, 16, 9, 17, 151851, 151854, 184621, 151846, 151847, 151853]  # "1*2"


def test_bad_grids(layout):
    with pytest.raises(ValueError, match="outside"):
        layout.view_tokens(np.array([[0, CODEBOOK]]))
    with pytest.raises(ValueError, match=r"\[h, w\]"):
        layout.view_tokens(np.zeros(4, np.int32))
    with pytest.raises(ValueError, match="integer"):
        layout.view_tokens(np.zeros((2, 2), np.float32))


def test_vq_encoder_on_real_bridge_frames(bridge, vqvae):
    images = bridge["views"]["image_0"][0][:3]  # [3, 64, 64, 3] uint8, real photos
    enc = VQImageEncoder(vqvae, batch_size=2)
    grids = enc.encode(images)
    assert enc.spatial_factor == 8 and enc.grid_shape(64, 64) == (8, 8)
    assert len(grids) == 3 and all(g.shape == (8, 8) and g.dtype == np.int32 for g in grids)
    assert all(g.min() >= 0 and g.max() < CODEBOOK for g in grids)
    assert len(np.unique(np.stack(grids))) > 3  # real content, not a constant grid
    # Same as calling the model directly with Emu3's [-1, 1] normalization.
    px = torch.tensor(images).permute(0, 3, 1, 2).float() / 127.5 - 1.0
    with torch.no_grad():
        direct = vqvae.encode(px, torch.tensor([[64, 64]] * 3)).image_tokens
    for g, d in zip(grids, direct):
        np.testing.assert_array_equal(g, d.numpy())
    with pytest.raises(ValueError, match="multiple"):
        enc.encode(np.zeros((1, 60, 64, 3), np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        enc.encode(np.zeros((1, 64, 64, 3), np.float32))


def test_vq_encode_handles_the_old_list_return(bridge, vqvae):
    class ListReturningVQVAE(Emu3VQVAE):  # transformers 4.48-4.57: encode returns the grids themselves
        def encode(self, pixel_values, image_sizes):
            return list(super().encode(pixel_values, image_sizes).image_tokens)

    old = ListReturningVQVAE(vqvae.config)
    old.load_state_dict(vqvae.state_dict())
    px = torch.tensor(bridge["views"]["image_1"][1][:2]).permute(0, 3, 1, 2).float() / 127.5 - 1.0
    sizes = torch.tensor([[64, 64]] * 2)
    with torch.no_grad():
        for a, b in zip(vq_encode(old.eval(), px, sizes), vq_encode(vqvae, px, sizes)):
            assert torch.equal(a, b)
