"""From nothing to training shards for Meta-World: demonstrations, a fitted VQ model, an action tokenizer, shards.

``build_sim_data(out_dir, cfg, tokenizer=...)`` runs each step once and reuses its output afterwards (every part
is written atomically, so a killed build resumes at the part it was in)::

    out_dir/
        demos/                      LeRobot v3.0 dataset of expert episodes (frames unless state-only, state, actions, instructions)
        vqvae/                      Emu3 VQ-VAE fitted on the demo frames (+ vq_fit_report.json)
        text_tokenizer/             byte-level BPE on the instructions + Emu3 specials + visual (+ state) tokens
        tokenizers/<name>/          one action tokenizer per name (OmniSAT, FAST, BEAST, binning, ...)
        shards/<name>/              pretokenized shards made with that tokenizer, and mixture.yaml

Episodes of seeds ``0 .. episodes_per_task - 1`` (plus replacements for failed expert runs) are the training data;
the closed-loop evaluation uses seeds from :data:`~omnisat_train.sim.closed_loop.EVAL_SEED_BASE`, never seen.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from omnisat_train.atomic import atomic_directory, atomic_write_text
from omnisat_train.sim.demos import CAMERA_KEY, EMBODIMENT, STATE_KEY, record_demos
from omnisat_train.sim.metaworld import ACTION_DIM, FPS

#: Action tokenizers the benchmark compares, by name: (fit kind, config overrides / options).
TOKENIZERS = ("omnisat", "omnisat_paper", "omnisat_place", "fast", "beast", "binning")


@dataclass(frozen=True)
class SimDataConfig:
    """The demonstrations and how they become samples."""

    tasks: tuple[str, ...] = ("reach-v3", "push-v3", "pick-place-v3")
    """Meta-World tasks to demonstrate."""
    episodes_per_task: int = 200
    """Successful expert episodes per task (60 measured too few: a small policy memorizes the layouts,
    `docs/closed_loop.md`)."""
    image_size: int = 64
    camera: str = "corner"
    action_noise: float = 0.0
    """DART noise on the executed expert actions (the recorded ones stay clean)."""
    chunk_steps: int = 16
    """Action chunk T in steps (0.2 s at 80 Hz)."""
    tail_steps: int | None = None
    """Expert steps recorded after each demonstration's first success (None: ``chunk_steps``), so that samples
    start all the way to the success and the final approach is trained (``omnisat_train.sim.demos``). 48 was
    measured too (``docs/closed_loop.md``, session 10): it stops a policy drifting past the reach goal, but at the
    same step budget reach did not move (0.78) and push / pick-place fell (0.92 -> 0.60, 0.76 -> 0.36)."""
    expert_aim: str = "fingertips"
    """Where the scripted experts steer (``omnisat_train.sim.metaworld.EXPERT_AIMS``): ``"fingertips"`` puts the
    fingertips' centre, where reach's success is measured, on the goal; ``"hand"`` is Meta-World's own experts, which
    put the hand 4.5 cm above the fingertips there and leave them 5 mm inside the success radius. Measured with the
    same recipe, 800 steps: reach 0.44 (hand) -> 0.90 (fingertips) (``docs/closed_loop.md``, session 11). Push and
    pick-place are measured at the object: the same expert either way."""
    keyframe_stride_steps: int = 4
    """Steps between training keyframes (every keyframe is one sample: the policy sees the current frame only)."""
    state_bins: int = 256
    """Bins per state dimension (0: no state input)."""
    state_tokens: bool = True
    """One ``<|state NNNN|>`` token per state dimension (False: the bins as digits, ~4 tokens each, pi0-FAST's
    way; ``docs/closed_loop.md`` has the measurement)."""
    use_images: bool = True
    """Feed the camera frame (False: state only, to measure what vision adds)."""
    vq_epochs: float | None = None
    """Epochs of the VQ-VAE fit over the demo keyframes (None: ``fit_vqvae``'s measured default)."""

    @property
    def state_token_bins(self) -> int:
        """How many ``<|state NNNN|>`` tokens the text tokenizer holds: ``state_bins`` with state tokens, 0 with
        digits or without a state (then there are no bins for ``data.state_jitter`` to move)."""
        return self.state_bins if self.state_tokens else 0

    @property
    def demo_tail_steps(self) -> int:
        """The demonstrations' steps after success: ``tail_steps``, or the chunk length when unset."""
        return self.chunk_steps if self.tail_steps is None else self.tail_steps


@dataclass
class SimArtifacts:
    root: Path
    shard_dir: Path
    mixture: Path
    action_tokenizer: Path
    text_tokenizer: Path
    vqvae: Path | None
    info: dict[str, Any] = field(default_factory=dict)


def _layout():
    from omnisat_train.tokenizer.layout import ActionLayout

    return ActionLayout(dim=ACTION_DIM, position=(0, 1, 2), gripper=(3,))


def embodiment_spec(demos: Path, cfg: SimDataConfig):
    from omnisat_train.data.embodiment import EmbodimentSpec, SourceSpec

    options: dict[str, Any] = {"state_keys": [STATE_KEY]} if cfg.state_bins else {}
    return EmbodimentSpec(
        name=EMBODIMENT, source=SourceSpec("lerobot", str(demos), options), layout=_layout(), fps=FPS,
        chunk_s=cfg.chunk_steps / FPS, keyframe_stride_s=cfg.keyframe_stride_steps / FPS,
        camera_views=(CAMERA_KEY.format(cfg.camera),) if cfg.use_images else (), state_bins=cfg.state_bins,
    )  # fmt: skip


def fit_tokenizer(name: str, episodes: list[np.ndarray], chunk_steps: int, out: Path) -> Any:
    """Fit action tokenizer ``name`` (:data:`TOKENIZERS`) on the demo actions and save it to ``out``."""
    from omnisat_train.tokenizer.config import preset
    from omnisat_train.tokenizer.fit import EmbodimentData
    from omnisat_train.tokenizer.registry import fit_action_tokenizer

    data = [EmbodimentData(EMBODIMENT, episodes, _layout())]
    if name == "omnisat":
        tok = fit_action_tokenizer("omnisat", data, preset("default", chunk_len=chunk_steps), progress=False)
    elif name == "omnisat_paper":
        tok = fit_action_tokenizer("omnisat", data, preset("paper", chunk_len=chunk_steps), progress=False)
    elif name == "omnisat_place":  # the default with the place coder (docs/tokenizer.md, round 9)
        cfg = preset("default", chunk_len=chunk_steps, coder="place")
        tok = fit_action_tokenizer("omnisat", data, cfg, progress=False)
    elif name in ("fast", "beast", "binning"):
        tok = fit_action_tokenizer(name, data, None, chunk_len=chunk_steps, stride=max(1, chunk_steps // 4))
    else:
        raise ValueError(f"unknown action tokenizer {name!r} (known: {', '.join(TOKENIZERS)})")
    tok.save_pretrained(str(out))
    return tok


def _check_demos(demos: Path, cfg: SimDataConfig) -> None:
    """A reused work folder must hold the demonstrations ``cfg`` asks for (they are cached, never re-recorded)."""
    path = demos / "meta" / "omnisat_demos.json"
    if not path.is_file():
        return
    rec = json.loads(path.read_text())
    want = {"tasks": sorted(cfg.tasks), "episodes": cfg.episodes_per_task, "action_noise": cfg.action_noise,
            "tail_steps": cfg.demo_tail_steps, "expert_aim": cfg.expert_aim, "image_size": cfg.image_size,
            "camera": cfg.camera}  # fmt: skip
    got = {"tasks": sorted(rec["tasks"]), "episodes": min(t["kept"] for t in rec["tasks"].values()),
           "action_noise": rec["action_noise"], "tail_steps": rec.get("tail_steps", 0),  # older folders: none
           "expert_aim": rec.get("expert_aim", "hand"), "image_size": rec["image_size"],
           "camera": rec["camera"]}  # fmt: skip
    if got != want:
        raise ValueError(f"{demos}: recorded with {got}, this run asks for {want}; use another work folder")
    if cfg.use_images and not rec.get("frames", True):  # frames serve state-only runs too, not the other way round
        raise ValueError(f"{demos}: recorded without camera frames (a state-only run), this run asks for images; "
                         "use another work folder")  # fmt: skip


def build_sim_data(out_dir: str | Path, cfg: SimDataConfig, *, tokenizer: str = "omnisat", demo_workers: int = 1,
                   progress: bool = True) -> SimArtifacts:  # fmt: skip
    """Build (or reuse) everything a Meta-World training run needs with action tokenizer ``tokenizer``;
    ``demo_workers`` processes record the demonstrations (the data is the same for any number)."""
    from transformers import PreTrainedTokenizerFast

    from omnisat_train.core.state import add_state_tokens, state_token_count
    from omnisat_train.core.vision import VQImageEncoder
    from omnisat_train.data.pretokenize import pretokenize
    from omnisat_train.data.spec_episodes import read_spec_episodes
    from omnisat_train.data.tokenization import Tokenizers
    from omnisat_train.episodes.episode import Episode
    from omnisat_train.smoke.text_tokenizer import train_instruction_tokenizer
    from omnisat_train.tokenizer.registry import load_action_tokenizer

    root = Path(out_dir).resolve()
    root.mkdir(parents=True, exist_ok=True)
    demos = root / "demos"
    if not (demos / "meta" / "info.json").is_file():
        record_demos(cfg.tasks, cfg.episodes_per_task, demos, image_size=cfg.image_size, camera=cfg.camera,
                     action_noise=cfg.action_noise, tail_steps=cfg.demo_tail_steps, expert_aim=cfg.expert_aim,
                     frames=cfg.use_images, workers=demo_workers, progress=progress)  # fmt: skip
    _check_demos(demos, cfg)
    spec = embodiment_spec(demos, cfg)
    episodes = [e for e in read_spec_episodes(spec) if isinstance(e, Episode)]

    vq_dir = root / "vqvae"
    frames = None
    if cfg.use_images:
        from omnisat_train.data.vq_fit import fit_vqvae, load_fitted_vqvae

        if not (vq_dir / "config.json").is_file():
            keyframes = np.concatenate([e.frames[:: cfg.keyframe_stride_steps, 0] for e in episodes])
            fit_vqvae(keyframes, vq_dir, epochs=cfg.vq_epochs, progress=progress)
        frames = VQImageEncoder(load_fitted_vqvae(vq_dir))  # checksums + fingerprint checked
    codebook = frames.codebook_size if frames is not None else None

    text_dir = root / "text_tokenizer"
    if not (text_dir / "tokenizer.json").is_file():
        texts = [*sorted({e.instruction for e in episodes if e.instruction}), " ".join(map(str, range(256)))]
        text = train_instruction_tokenizer(texts, vocab_size=384, codebook_size=codebook or 1)
        if cfg.state_token_bins:
            add_state_tokens(text, cfg.state_token_bins)
        with atomic_directory(text_dir) as tmp:
            text.save_pretrained(tmp)
    text = PreTrainedTokenizerFast.from_pretrained(text_dir)
    want = cfg.state_token_bins
    if state_token_count(text) != want:
        raise ValueError(f"{text_dir}: holds {state_token_count(text)} state tokens, this run asks for {want}; "
                         "use another work folder")  # fmt: skip

    tok_dir = root / "tokenizers" / tokenizer
    if (tok_dir / "tokenizer_config.json").is_file():
        action = load_action_tokenizer(tok_dir)
    else:
        action = fit_tokenizer(tokenizer, [e.actions for e in episodes], cfg.chunk_steps, tok_dir)

    shard_dir = root / "shards" / tokenizer
    pretokenize([spec], Tokenizers(action=action, frames=frames, text=text), shard_dir, episodes={EMBODIMENT: episodes},
                episodes_per_shard=64, progress=progress)  # fmt: skip
    mixture = shard_dir / "mixture.yaml"
    atomic_write_text(mixture, json.dumps({
        "name": f"metaworld_{tokenizer}", "description": "Meta-World expert demonstrations",
        "sources": [{"embodiment": EMBODIMENT, "shards": f"{EMBODIMENT}/shard-*.tar", "weight": 1}],
    }, indent=2))  # fmt: skip  (JSON is YAML)
    info = {"config": asdict(cfg), "tokenizer": tokenizer, "episodes": len(episodes),
            "steps": int(sum(len(e) for e in episodes))}  # fmt: skip
    return SimArtifacts(root, shard_dir, mixture, tok_dir, text_dir, vq_dir if cfg.use_images else None, info)
