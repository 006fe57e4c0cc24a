"""Visual tokens: Emu3's image layout built from integer VQ grids, and an adapter over transformers' ``Emu3VQVAE``.

One camera view with a VQ grid of ``h`` rows and ``w`` columns becomes, exactly as Emu3 writes it
(``emu3/mllm/processing_emu3.py``: ``boi + f"{h}*{w}" + img + rows joined by eol + eol + eof + eoi``)::

    <|image start|> "h*w" <|image token|> v(0,0) .. v(0,w-1) eol  ...  v(h-1,0) .. v(h-1,w-1) eol  eof <|image end|>

i.e. ``h * (w + 1) + len("h*w") + 4`` tokens. The ids are written directly from the grid (``visual_offset + code``);
only the ``"h*w"`` text goes through a table of digit ids. A frame may have several views (one block each, in
order) or none.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from omnisat_train.core.records import TokenType

# Emu3's own ids (BAAI tokenizer: Qwen's tiktoken BPE + specials; see ../docs or the Emu3 tokenizer files).
EMU3_VISUAL_OFFSET = 151854  # <|visual token 000000|>
EMU3_CODEBOOK_SIZE = 32768
EMU3_IMAGE_TOKEN = 151851  # <|image token|>
EMU3_IMAGE_START = 151852  # <|image start|>
EMU3_IMAGE_END = 151853  # <|image end|>
EMU3_EOL = 151846  # <|extra_200|>
EMU3_EOF = 151847  # <|extra_201|>
# Qwen's byte-level BPE starts with the printable ASCII bytes in order ("!" = 0), and its pre-tokenizer splits
# numbers into single digits, so "64*64" is always the five tokens 21 19 9 21 19.
EMU3_SIZE_CHAR_IDS = {"*": 9, **{str(d): 15 + d for d in range(10)}}

VISUAL_TOKEN = "<|visual token {:06d}|>"
SIZE_CHARS = "0123456789*"


@dataclass(frozen=True)
class ImageLayout:
    """The token ids of Emu3's image layout for one model vocabulary."""

    visual_offset: int
    """Model id of VQ code 0 (codes are contiguous)."""
    codebook_size: int
    """Number of VQ codes; grids with codes outside ``[0, codebook_size)`` are rejected."""
    image_start_id: int
    """``<|image start|>``."""
    image_token_id: int
    """``<|image token|>``: separates the ``"h*w"`` text from the rows."""
    image_end_id: int
    """``<|image end|>``."""
    eol_id: int
    """End of each grid row."""
    eof_id: int
    """End of the frame (after the last row's eol)."""
    size_char_ids: Mapping[str, int] = field(default_factory=lambda: dict(EMU3_SIZE_CHAR_IDS))
    """Text id of each character of ``"{h}*{w}"`` (digits and ``*``)."""

    def __post_init__(self) -> None:
        missing = set(SIZE_CHARS) - set(self.size_char_ids)
        if missing:
            raise ValueError(f"ImageLayout.size_char_ids lacks {sorted(missing)}")

    @classmethod
    def emu3(cls) -> ImageLayout:
        """The layout of the BAAI Emu3 vocabulary (184,622 ids)."""
        return cls(
            visual_offset=EMU3_VISUAL_OFFSET,
            codebook_size=EMU3_CODEBOOK_SIZE,
            image_start_id=EMU3_IMAGE_START,
            image_token_id=EMU3_IMAGE_TOKEN,
            image_end_id=EMU3_IMAGE_END,
            eol_id=EMU3_EOL,
            eof_id=EMU3_EOF,
        )

    @classmethod
    def from_tokenizer(
        cls,
        tokenizer: Any,
        codebook_size: int,
        *,
        image_start: str = "<|image start|>",
        image_token: str = "<|image token|>",
        image_end: str = "<|image end|>",
        eol: str = "<|extra_200|>",
        eof: str = "<|extra_201|>",
    ) -> ImageLayout:
        """Read the ids from an HF text tokenizer holding Emu3's token names (checked, never guessed)."""

        def one(token: str) -> int:
            ids = tokenizer.convert_tokens_to_ids([token])
            if not ids or ids[0] is None or ids[0] == tokenizer.unk_token_id:
                raise ValueError(f"the text tokenizer has no token {token!r}")
            return int(ids[0])

        offset = one(VISUAL_TOKEN.format(0))
        last = one(VISUAL_TOKEN.format(codebook_size - 1))
        if last != offset + codebook_size - 1:
            raise ValueError(
                f"visual tokens are not contiguous: code 0 -> {offset}, code {codebook_size - 1} -> {last}"
            )
        chars = {}
        for c in SIZE_CHARS:
            ids = tokenizer.encode(c, add_special_tokens=False)
            if len(ids) != 1:
                raise ValueError(f"the text tokenizer encodes {c!r} as {len(ids)} tokens")
            chars[c] = ids[0]
        layout = cls(
            offset,
            codebook_size,
            one(image_start),
            one(image_token),
            one(image_end),
            one(eol),
            one(eof),
            chars,
        )
        probe = "12*345"
        if tokenizer.encode(probe, add_special_tokens=False) != layout.size_ids(12, 345):
            raise ValueError(
                "the text tokenizer merges digits; Emu3's layout assumes one token per digit of 'h*w'"
            )
        return layout

    # ------------------------------------------------------------------------------------------------- layout
    def size_ids(self, h: int, w: int) -> list[int]:
        return [self.size_char_ids[c] for c in f"{h}*{w}"]

    def num_view_tokens(self, h: int, w: int) -> int:
        """Tokens of one view with an ``h × w`` grid."""
        return h * (w + 1) + len(f"{h}*{w}") + 4

    def num_frame_tokens(self, shapes: Sequence[tuple[int, int]]) -> int:
        return sum(self.num_view_tokens(h, w) for h, w in shapes)

    def view_tokens(self, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(ids, token_type)`` of one view: int64 model ids and int8 :class:`TokenType` per token."""
        grid = np.asarray(grid)
        if grid.ndim != 2 or grid.size == 0:
            raise ValueError(f"a VQ grid must be a non-empty [h, w] array, got shape {grid.shape}")
        if not np.issubdtype(grid.dtype, np.integer):
            raise ValueError(f"a VQ grid must hold integer codes, got dtype {grid.dtype}")
        if grid.min() < 0 or grid.max() >= self.codebook_size:
            raise ValueError(
                f"VQ code {int(grid.min() if grid.min() < 0 else grid.max())} outside [0, {self.codebook_size})"
            )
        h, w = grid.shape
        size = self.size_ids(h, w)
        # Rows with an eol column appended: [h, w + 1], flattened row-major.
        body = np.empty((h, w + 1), dtype=np.int64)
        body[:, :w] = grid.astype(np.int64) + self.visual_offset
        body[:, w] = self.eol_id
        ids = np.concatenate(
            [
                [self.image_start_id],
                size,
                [self.image_token_id],
                body.reshape(-1),
                [self.eof_id, self.image_end_id],
            ]
        ).astype(np.int64)
        types = np.full(len(ids), TokenType.SPECIAL, dtype=np.int8)
        types[1 : 1 + len(size)] = TokenType.TEXT
        vis = np.zeros((h, w + 1), dtype=bool)
        vis[:, :w] = True
        types[2 + len(size) : 2 + len(size) + vis.size][vis.reshape(-1)] = TokenType.VISUAL
        return ids, types

    def frame_tokens(self, views: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """All views of one frame, one block each; a frame without views gives empty arrays."""
        if not views:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int8)
        parts = [self.view_tokens(v) for v in views]
        return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])

    def parse_view(self, ids: Sequence[int]) -> np.ndarray:
        """Inverse of :meth:`view_tokens` for one block (for generated frames and for tests)."""
        ids = [int(i) for i in ids]
        if not ids or ids[0] != self.image_start_id or ids[-2:] != [self.eof_id, self.image_end_id]:
            raise ValueError("not an image block: expected <|image start|> ... eof <|image end|>")
        try:
            sep = ids.index(self.image_token_id)
        except ValueError:
            raise ValueError("image block without <|image token|>") from None
        inv = {v: k for k, v in self.size_char_ids.items()}
        h, w = (int(x) for x in "".join(inv[i] for i in ids[1:sep]).split("*"))
        body = np.asarray(ids[sep + 1 : -2], dtype=np.int64)
        if body.size != h * (w + 1):
            raise ValueError(f"image block has {body.size} body tokens, {h}*{w} needs {h * (w + 1)}")
        body = body.reshape(h, w + 1)
        if (body[:, w] != self.eol_id).any():
            raise ValueError("image block rows do not end with eol")
        return (body[:, :w] - self.visual_offset).astype(np.int32)


# ---------------------------------------------------------------------------------------------------- VQ encoder
def vq_encode(
    vqvae: torch.nn.Module, pixel_values: torch.Tensor, image_sizes: torch.Tensor
) -> list[torch.Tensor]:
    """``Emu3VQVAE.encode`` as a list of ``[h, w]`` code grids, whatever the transformers version.

    transformers 4.48-4.57 return the grids themselves (a list, or a ``[B, h, w]`` tensor); 5.x returns an
    ``Emu3VQVAEModelOutput`` with ``.image_tokens``. This is the one place that knows.
    """
    out = vqvae.encode(pixel_values, image_sizes)
    tokens = getattr(out, "image_tokens", out)
    if isinstance(tokens, torch.Tensor):
        tokens = list(tokens.unbind(0)) if tokens.ndim == 3 else [tokens]
    tokens = list(tokens)
    if len(tokens) != len(pixel_values):
        raise RuntimeError(f"Emu3VQVAE.encode returned {len(tokens)} grids for {len(pixel_values)} images")
    return tokens


class VQImageEncoder:
    """Encodes batches of RGB images into Emu3 VQ grids with a transformers ``Emu3VQVAE``.

    Images are ``[B, H, W, 3]`` uint8 (what cameras and datasets give); they are scaled to ``[0, 1]`` and
    normalized with ``image_mean`` / ``image_std``. Emu3's VQ tokenizer sees ``[-1, 1]`` (mean = std = 0.5, the
    default here); pass the values of the checkpoint's ``preprocessor_config.json`` otherwise
    (:meth:`from_image_processor` does). ``H`` and ``W`` must be multiples of the spatial factor: resizing is the
    data pipeline's decision (Emu3 uses ``smart_resize`` to a target area), not something done silently here.
    """

    def __init__(
        self,
        vqvae: torch.nn.Module,
        *,
        image_mean: Sequence[float] = (0.5, 0.5, 0.5),
        image_std: Sequence[float] = (0.5, 0.5, 0.5),
        batch_size: int = 32,
    ) -> None:
        self.vqvae = vqvae.eval()
        self.spatial_factor = int(2 ** (len(vqvae.config.channel_multiplier) - 1))
        self.codebook_size = int(vqvae.config.codebook_size)
        self.mean = torch.tensor(image_mean, dtype=torch.float32).view(1, 3, 1, 1)
        self.std = torch.tensor(image_std, dtype=torch.float32).view(1, 3, 1, 1)
        self.batch_size = batch_size

    @classmethod
    def from_image_processor(
        cls, vqvae: torch.nn.Module, image_processor: Any, **kwargs: Any
    ) -> VQImageEncoder:
        """Take mean/std from an ``Emu3ImageProcessor`` (``rescale_factor`` must be 1/255)."""
        if abs(float(image_processor.rescale_factor) - 1 / 255) > 1e-9:
            raise ValueError(f"expected rescale_factor 1/255, got {image_processor.rescale_factor}")
        return cls(
            vqvae, image_mean=image_processor.image_mean, image_std=image_processor.image_std, **kwargs
        )

    def grid_shape(self, height: int, width: int) -> tuple[int, int]:
        """VQ grid ``(h, w)`` of an image of ``height × width`` pixels."""
        return height // self.spatial_factor, width // self.spatial_factor

    @torch.no_grad()
    def encode(self, images: np.ndarray | torch.Tensor) -> list[np.ndarray]:
        """``[B, H, W, 3]`` uint8 images -> ``B`` int32 ``[H/f, W/f]`` grids."""
        images = torch.as_tensor(images)
        if images.ndim == 3:
            images = images[None]
        if images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"expected [B, H, W, 3] RGB images, got shape {tuple(images.shape)}")
        if images.dtype != torch.uint8:
            raise ValueError(f"expected uint8 images (0-255), got {images.dtype}")
        _, height, width, _ = images.shape
        f = self.spatial_factor
        if height % f or width % f:
            raise ValueError(f"image size {height}x{width} is not a multiple of the VQ spatial factor {f}")
        param = next(self.vqvae.parameters())
        grids: list[np.ndarray] = []
        for chunk in images.split(self.batch_size):
            px = (chunk.permute(0, 3, 1, 2).float() / 255.0 - self.mean) / self.std
            sizes = torch.tensor([[height, width]] * len(chunk))
            for g in vq_encode(self.vqvae, px.to(param.device, param.dtype), sizes):
                grids.append(g.to("cpu", torch.int32).numpy())
        return grids
