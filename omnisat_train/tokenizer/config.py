"""OmniSAT tokenizer configuration (frozen dataclasses; every field documented) and named presets."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Literal

from .bspline import KNOT_PLACEMENTS


@dataclass(frozen=True)
class GroupConfig:
    """Spline and codebook settings of one part group (shared by every embodiment that has the group)."""

    codebook_size: int = 256
    """Codes per residual level."""
    degree: int = 3
    """B-spline degree (0 = piecewise constant, the paper's gripper setting)."""
    num_ctrl: int | Literal["chunk_len"] | None = None
    """Control points per DoF; None takes :attr:`OmniSATConfig.num_ctrl`; ``"chunk_len"`` one per fitted step (a
    degree-0 gripper then represents every switch time exactly)."""
    num_levels: int | None = None
    """Residual levels of this group; None takes :attr:`OmniSATConfig.num_levels` (a binary gripper needs fewer).
    With :attr:`scalar_step` the group has one code per control point instead (its KLT components)."""
    scalar_step: float | None = None
    """None: residual VQ (the paper's). A float: the ``klt`` quantizer: the control points of each DoF are rotated by
    a KLT (PCA fitted on the training control points, shared by the group's DoFs) and every component is rounded to
    a multiple of this step (normalized units), its symbol ``round(c / step) + codebook_size // 2`` clipped to
    ``[0, codebook_size)``; the BPE then entropy-codes the symbols (small components round to the zero symbol and
    merge into runs). The rate knob: a smaller step costs more tokens for a lower error (``quantize.py``)."""
    klt_space: Literal["control", "trajectory"] = "control"
    """Where the ``klt`` quantizer's components are orthonormal. ``"control"``: in control-point space (the first
    KLT version). ``"trajectory"``: in the space of the decoded trajectory at ``chunk_len`` steps (the metric
    ``B^T B`` of the spline basis ``B``), so that rounding any component by one step moves the decoded chunk by
    the same amount, as FAST's orthonormal DCT does. A spline's control points swing wider than the curve in their
    high-frequency components, which the control-space KLT paid full rate for although the decode smooths them
    out: the trajectory space spends 4-13% fewer ideal tokens at the same error (docs/tokenizer.md)."""
    scalar_rounding: float = 0.5
    """The ``klt`` quantizer's rounding offset ``f``: a component's integer is ``sign(c) floor(|c| / step + f)``.
    0.5 rounds to the nearest multiple of the step; below 0.5 the zero bin widens (a dead zone, as video coders
    quantize transform coefficients), so more small components become the zero symbol the BPE merges into runs,
    for a slightly larger error per component (at most ``(1 - f) step``). Decoding is the same either way."""


#: Default epoch budget of a fit (see :attr:`OmniSATConfig.epochs`).
DEFAULT_EPOCHS = 2.0

#: Fields added after format 1, with the value that reproduces the behaviour before they existed: left out of
#: :meth:`OmniSATConfig.to_dict` (and the content hash) while they hold it, filled in when a saved file lacks them.
LEGACY_FIELDS: dict[str, Any] = {"end_of_dof": False, "short_fit": "ridge", "knots": "uniform", "coder": "bpe"}
GROUP_LEGACY_FIELDS: dict[str, Any] = {"scalar_step": None, "klt_space": "control", "scalar_rounding": 0.5}


def _paper_groups() -> dict[str, GroupConfig]:
    """The paper's part groups: 256/256/64 codes, cubic position/rotation, piecewise-constant gripper."""
    return {
        "position": GroupConfig(codebook_size=256, degree=3),
        "rotation": GroupConfig(codebook_size=256, degree=3),
        "gripper": GroupConfig(codebook_size=64, degree=0),
    }


#: The default quantizer of a continuous group: one control point per fitted step, KLT, step 0.1 (normalized
#: units), 512 symbols. Chosen on robosuite and PUMA (held-out episodes; MyoDM wrist, Adroit door and MyoDM hand
#: only reported): step 0.1 lands near the error of FAST at scale 10; 512 symbols leave the 2048 vocabulary ~5%
#: fewer tokens than 1024 at equal error (docs/tokenizer.md). The KLT orthonormal in the trajectory's space
#: (round 3): robosuite 13% fewer tokens at the same error. A dead zone (rounding offset 0.4, round 5): 1-4% fewer
#: tokens at the same error. N = T with the ridge at 1e-6 (round 6): no fit floor, so the rounding alone sets the
#: error on any data; N = 20 had left Adroit's 100 Hz hand joints a floor of 6.7e-2 that no step could go below.
DEFAULT_CONTINUOUS = GroupConfig(
    codebook_size=512, degree=3, num_ctrl="chunk_len", scalar_step=0.1, klt_space="trajectory", scalar_rounding=0.4
)


def _default_groups() -> dict[str, GroupConfig]:
    """Position and rotation (and any group not listed, :attr:`OmniSATConfig.default_group`): KLT + scalar
    quantization (:data:`DEFAULT_CONTINUOUS`). The gripper as before: one degree-0 segment per step and one 64-code
    level, every switch time a code (robosuite: gripper MAE 0.015 -> 0.006 at 3 codes fewer per chunk)."""
    return {
        "position": DEFAULT_CONTINUOUS,
        "rotation": DEFAULT_CONTINUOUS,
        "gripper": GroupConfig(codebook_size=64, degree=0, num_ctrl="chunk_len", num_levels=1),
    }


@dataclass(frozen=True)
class OmniSATConfig:
    """Everything that determines an OmniSAT tokenizer and how it is fitted."""

    # --- consistency encoding ---
    num_ctrl: int = 12
    """B-spline control points N per DoF (the codeword dimension). 12 lowers the fit floor below N=8's at the same
    token count (robosuite 1.4e-2 vs 2.2e-2, MyoDM wrist 1.9e-3 vs 5.0e-3)."""
    ridge: float = 1e-6
    """Ridge λ of the least-squares spline fit. 1e-6 (round 6) leaves an N = T spline free to interpolate, so the
    default's trajectory-space KLT sees every detail of the chunk and the rounding alone decides what is kept;
    1e-3 (the paper and tiny presets, and every file saved before round 6) shrinks the chunk's high-frequency
    part, a fit floor of 2.4e-2 on Adroit's hand joints at N = T = 30. Where N < T the two fit alike."""
    short_fit: Literal["ridge", "curvature"] = "curvature"
    """How a spline of degree >= 1 fits a chunk shorter than its control points (T < N, e.g. a 10-step chunk for
    the default's N = 30): ``"curvature"`` passes through the steps with the least bending between them (a
    P-spline's second-difference penalty, ``bspline.py``); ``"ridge"`` (files saved before round 6) lets
    :attr:`ridge` choose, which at the default's 1e-6 swings between the steps: robosuite, default fitted at
    T = 30, 10-step chunks: 13.3 tokens at MAE 1.3e-2 with ``"curvature"``, 29.5 at 2.7e-2 with ``"ridge"``."""
    knots: Literal["uniform", "averaged"] = "averaged"
    """Where the splines of degree >= 2 put their interior knots: ``"averaged"`` (round 7) by de Boor's knot
    averaging of N evenly spaced parameters, which keeps an N = T fit well conditioned at every T (smallest
    eigenvalue of ``BᵀB`` 6.9e-2); ``"uniform"`` (the paper and tiny presets, and every file saved before round 7)
    evenly, whose N = T fit has a near-invisible alternating mode (smallest eigenvalue 3.6e-5 at T = 30, 6e-15 at
    T = 100): a fit floor wherever the ridge exceeds it, and rounding error that shows up at any horizon other than
    the fitted one (``bspline.py``)."""
    resample_short: bool = True
    """A degree-0 group fits a chunk of T < N steps on its own N-step grid (each grid point takes the nearest step)
    and reads a horizon H < N back from it, so every T >= 2 decodes its steps back. False is the plain ridge fit of
    earlier versions, whose empty segments quantize to the zero code: the default 30-segment gripper decoded 10-step
    chunks to 0.0 on every step (``bspline.py``)."""
    groups: dict[str, GroupConfig] = field(default_factory=_default_groups)
    """Per-group settings; groups not listed use :attr:`default_group`."""
    default_group: GroupConfig = DEFAULT_CONTINUOUS
    """Settings for groups not in :attr:`groups` (e.g. ``fingers``)."""

    # --- encodable range ---
    encode_margin: float = 2.0
    """How far beyond the robust range [-1, 1] (normalized units: the 1st/99th training percentiles) encode
    accepts a value; the fitted min/max widen it where they lie further out. Beyond, encode raises or clips
    (``clip=True``). 2.0 (|x| <= 3: the percentile range widened by its own width on each side) keeps real held-out
    episodes encodable (bundled Bridge: up to |x| = 2.07) while the error is still bounded: robosuite, default
    config, relative MAE 8.8% in range, 9.2% for chunks peaking at |x| = 2, 17% at 3, then 33% at 5 and 94% at 100x
    (silent before)."""

    # --- residual VQ ---
    num_levels: int = 8
    """Residual levels L per group."""
    residual_tol: float | None = 0.04
    """Variable-rate RVQ: a DoF whose residual before a level has RMS <= this (over its N codeword entries,
    normalized units) gets that level's zero code (code 0, pinned to the zero vector), so smooth or idle DoFs end
    in runs of one symbol that BPE merges; None codes every level. This is the rate knob: 0.04 ties FAST at MAE
    ~2e-2 (robosuite, MyoDM wrist); 0.02 / 0.01 cost 1.4x / 1.6x the tokens for 20-40% lower error."""
    encoder: Literal["identity", "mlp"] = "identity"
    """``identity`` quantizes control points directly; ``mlp`` learns a residual MLP encoder/decoder per group
    (the paper's RVQ-VAE)."""
    encoder_hidden: int = 128
    """Hidden width of the ``mlp`` encoder/decoder."""
    ema_decay: float = 0.99
    """EMA decay of the codebook updates."""
    commitment_weight: float = 1.0
    """λ1 of L_com."""
    drop_weight: float = 0.2
    """λ2 of L_drop (reconstruction through the layer-dropout path)."""
    layer_dropout: float = 0.1
    """Probability that a level is skipped (independently per level and item) during training."""
    dead_code_threshold: float = 1.0
    """A code whose EMA usage per batch falls below this restarts at a random residual of the batch."""
    kmeans_init_chunks: int = 16384
    """Chunks sampled for the residual k-means codebook initialization."""
    kmeans_iters: int = 20
    """Lloyd iterations per level of the k-means init."""

    # --- token stream ---
    order: Literal["dof_major", "level_major"] = "dof_major"
    """``dof_major``: every level of one DoF, then the next DoF (groups in order: the paper's [q_pos, q_rot,
    q_grip]); ``level_major``: level 1 of every DoF, then level 2, ... (a truncated stream decodes coarsely)."""
    end_of_dof: bool = True
    """End a DoF's trailing run of zero codes (the KLT's zero component, the variable-rate RVQ's zero code) with one
    end-of-DoF symbol instead of spelling it out (``dof_major`` only). The same codes, decoded identically; the
    BPE reads about half the symbols (robosuite, the default: 121 -> 64 per chunk), and its encode is
    close to linear in symbols (docs/tokenizer.md). Files saved before it existed load with False."""
    symbol_map: Literal["group", "group_level"] = "group"
    """How codes map to BPE base symbols: one alphabet per group shared by its levels, or one per (group, level)."""
    bpe_vocab_size: int | None = 2048
    """BPE vocabulary (base alphabet included); None disables BPE (ids are the base symbols)."""
    bpe_min_frequency: int = 2
    """Minimum pair frequency for a BPE merge."""
    bpe_train_chunks: int = 50_000
    """Chunks whose code streams train the BPE merges (or the place coder's model)."""
    coder: Literal["bpe", "place"] = "bpe"
    """What turns the symbols into ids. ``bpe``: one id, one symbol string, anywhere. ``place``
    (:mod:`~omnisat_train.tokenizer.place_coder`): a dictionary of ``bpe_vocab_size`` words per stream place, so
    an id means a different string at each place; 10-30% fewer tokens at the same error on the dev sets
    (docs/tokenizer.md, round 9), but one id no longer has one meaning for a policy's embedding to learn."""

    # --- fitting ---
    chunk_len: int = 30
    """Steps per chunk (T) during fitting; encode/decode accept any T >= 2."""
    extra_chunk_lens: tuple[int, ...] = ()
    """Further chunk lengths sampled during fitting (consistency across horizons)."""
    steps: int | None = None
    """Optimizer/EMA steps; when set it wins over :attr:`epochs` (tests, benchmarks, a fixed budget)."""
    epochs: float | None = DEFAULT_EPOCHS
    """Without :attr:`steps`: train for this many passes over all stride-1 training windows (at least
    ``fit.MIN_EPOCH_STEPS`` steps, so a small dataset still gets some EMA steps), so the budget scales with the
    data: the earlier fixed 1000 steps x 8192 windows took minutes on 2 cores whatever the dataset's size
    (docs/tokenizer.md has the measured quality per budget). Set to None when :attr:`steps` is given (it does not
    apply then), so a config with explicit steps has the same fields, and content hash, as before the epoch default
    existed; an epochs value other than the default given together with steps is kept (and ignored by the fit)."""
    batch_size: int = 8192
    """Chunks per step (over all embodiments)."""
    lr: float = 2e-4
    """AdamW learning rate (learned encoder only)."""
    betas: tuple[float, float] = (0.9, 0.95)
    """AdamW betas."""
    weight_decay: float = 0.1
    """AdamW weight decay."""
    val_fraction: float = 0.1
    """Fraction of episodes (per embodiment) held out for the fit report."""
    seed: int = 0
    """Seed of every random choice in fitting: same data + config + seed -> identical tokenizer."""
    device: str = "cpu"
    """Device for fitting (``cuda`` where available); inference follows the tensors."""

    def group(self, name: str) -> GroupConfig:
        """The group's settings resolved: ``num_ctrl`` an int, ``num_levels`` the codes per DoF (the control points
        for a ``scalar_step`` group)."""
        g = self.groups.get(name, self.default_group)
        # "chunk_len": one control point per fitted step, but at least the degree + 1 a B-spline needs.
        n = max(self.chunk_len, g.degree + 1) if g.num_ctrl == "chunk_len" else g.num_ctrl or self.num_ctrl
        levels = n if g.scalar_step is not None else g.num_levels or self.num_levels
        return dataclasses.replace(g, num_ctrl=n, num_levels=levels)

    def __post_init__(self) -> None:
        if self.num_levels < 1:
            raise ValueError(f"num_levels must be >= 1, got {self.num_levels}")
        for name, g in {**self.groups, "default_group": self.default_group}.items():
            if isinstance(g.num_ctrl, str) and g.num_ctrl != "chunk_len":
                raise ValueError(
                    f"group {name!r}: num_ctrl must be an int, 'chunk_len' or None, got {g.num_ctrl!r}"
                )
            if g.num_levels is not None and g.num_levels < 1:
                raise ValueError(f"group {name!r}: num_levels must be >= 1, got {g.num_levels}")
            if g.scalar_step is not None and not g.scalar_step > 0:
                raise ValueError(f"group {name!r}: scalar_step must be > 0 or None, got {g.scalar_step}")
            if not 0 < g.scalar_rounding <= 0.5:
                raise ValueError(f"group {name!r}: scalar_rounding must be in (0, 0.5], got {g.scalar_rounding}")
            if g.klt_space not in ("control", "trajectory"):
                raise ValueError(f"group {name!r}: klt_space must be 'control' or 'trajectory', got {g.klt_space!r}")
        if self.steps is None and self.epochs is None:
            raise ValueError("set steps or epochs (the fit budget)")
        if self.steps is not None and self.steps < 0:
            raise ValueError(f"steps must be >= 0, got {self.steps}")
        if self.epochs is not None and not self.epochs > 0:
            raise ValueError(f"epochs must be > 0 or None, got {self.epochs}")
        if self.steps is not None and self.epochs == DEFAULT_EPOCHS:
            # Explicit steps with the default epochs: epochs does not apply (see the field's docstring). An epochs
            # value given with steps is kept (steps win in the fit), so a file of the earlier version that has both
            # keeps its dict and content hash.
            object.__setattr__(self, "epochs", None)
        if self.order not in ("dof_major", "level_major"):
            raise ValueError(f"order must be 'dof_major' or 'level_major', got {self.order!r}")
        if self.end_of_dof and self.order != "dof_major":
            raise ValueError(f"end_of_dof needs order='dof_major' (got {self.order!r}); set end_of_dof=False")
        if self.coder not in ("bpe", "place"):
            raise ValueError(f"coder must be 'bpe' or 'place', got {self.coder!r}")
        if self.coder == "place" and self.bpe_vocab_size is None:
            raise ValueError("coder='place' needs bpe_vocab_size (its words per place)")
        if self.symbol_map not in ("group", "group_level"):
            raise ValueError(f"symbol_map must be 'group' or 'group_level', got {self.symbol_map!r}")
        if self.encoder not in ("identity", "mlp"):
            raise ValueError(f"encoder must be 'identity' or 'mlp', got {self.encoder!r}")
        if not self.encode_margin >= 0:
            raise ValueError(f"encode_margin must be >= 0, got {self.encode_margin}")
        if self.residual_tol is not None and self.residual_tol <= 0:
            raise ValueError(f"residual_tol must be > 0 or None, got {self.residual_tol}")
        if not 0 <= self.layer_dropout < 1:
            raise ValueError(f"layer_dropout must be in [0, 1), got {self.layer_dropout}")
        if self.knots not in KNOT_PLACEMENTS:
            raise ValueError(f"knots must be one of {KNOT_PLACEMENTS}, got {self.knots!r}")
        if self.short_fit not in ("ridge", "curvature"):
            raise ValueError(f"short_fit must be 'ridge' or 'curvature', got {self.short_fit!r}")
        if self.chunk_len < 2 or any(t < 2 for t in self.extra_chunk_lens):
            raise ValueError("chunk lengths must be >= 2")

    def to_dict(self) -> dict[str, Any]:
        """Every field, except those added after format 1 while they hold the value that reproduces the earlier
        behaviour (:data:`LEGACY_FIELDS`): a tokenizer saved before they existed keeps its content hash and loads."""
        d = dataclasses.asdict(self)
        for k, v in LEGACY_FIELDS.items():
            if d.get(k, object()) == v:
                del d[k]
        for g in (*d["groups"].values(), d["default_group"]):
            for k, v in GROUP_LEGACY_FIELDS.items():
                if g.get(k, object()) == v:
                    del g[k]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> OmniSATConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"OmniSATConfig: unknown fields {sorted(unknown)}")
        d = {**LEGACY_FIELDS, **d}
        if "groups" in d:
            d["groups"] = {k: GroupConfig(**v) for k, v in d["groups"].items()}
        if "default_group" in d:
            d["default_group"] = GroupConfig(**d["default_group"])
        for k in ("betas", "extra_chunk_lens"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**d)


#: Named presets. ``paper`` is the paper's configuration applied literally (residual VQ in every group);
#: ``tiny`` the paper's groups small (tests, smoke runs); ``default`` is what
#: :class:`OmniSATConfig` gives (chosen from benchmarks/results/tokenizers.json, see docs/tokenizer.md).
PRESETS: dict[str, OmniSATConfig] = {
    "default": OmniSATConfig(),
    "paper": OmniSATConfig(
        num_ctrl=8,
        ridge=1e-3,
        knots="uniform",
        groups=_paper_groups(),
        default_group=GroupConfig(),
        num_levels=8,
        residual_tol=None,
        encoder="mlp",
        order="dof_major",
        end_of_dof=False,
        bpe_vocab_size=2048,
    ),
    # Small and fast: tests, CPU smoke runs.
    "tiny": OmniSATConfig(
        groups=_paper_groups(),
        default_group=GroupConfig(),
        residual_tol=None,
        ridge=1e-3,
        knots="uniform",
        num_ctrl=6,
        num_levels=4,
        steps=30,
        batch_size=1024,
        kmeans_init_chunks=2048,
        kmeans_iters=8,
        bpe_vocab_size=1024,
        bpe_train_chunks=4000,
    ),
}


def preset(name: str, **overrides: Any) -> OmniSATConfig:
    if name not in PRESETS:
        raise ValueError(f"unknown OmniSAT preset {name!r}; known: {sorted(PRESETS)}")
    return dataclasses.replace(PRESETS[name], **overrides)
