"""Every size and time budget of the check, for the GPU run and for the CPU dry run, in one place.

The GPU budgets add up to well under the 8 minutes the check may take on one H100 (the machine is lent for 15
minutes, start-up and transfers included); the dry run's sizes are the smallest that still exercise every code
path on a 2-core CI machine.
"""

from __future__ import annotations

from dataclasses import dataclass, field

#: Part names, in the order they run (``environment`` first: the others read what it found).
PARTS = ("environment", "packed_attention", "mfu", "memory", "zero_resume", "tokenizer")


@dataclass(frozen=True)
class Widths:
    """A decoder's shapes except its depth (Emu3 8.5B by default)."""

    hidden_size: int = 4096
    intermediate_size: int = 14_336
    num_attention_heads: int = 32
    num_key_value_heads: int = 8
    vocab_size: int = 184_622

    @property
    def kv_dim(self) -> int:
        return self.hidden_size // self.num_attention_heads * self.num_key_value_heads


EMU3 = Widths()
#: The CPU half of the packed-attention check on the GPU machine: small enough for fp32 eager at 1k tokens.
SMALL = Widths(
    hidden_size=256, intermediate_size=688, num_attention_heads=4, num_key_value_heads=2, vocab_size=4096
)
#: The dry run's decoder (cpu_smoke-sized).
TINY = Widths(
    hidden_size=64, intermediate_size=128, num_attention_heads=4, num_key_value_heads=2, vocab_size=512
)


@dataclass(frozen=True)
class PackedAttentionPlan:
    cuda_widths: Widths
    cuda_layers: int
    cuda_seq_len: int
    cuda_rows: tuple[tuple[int, ...], ...]
    """Sample lengths per packed row (each row sums to at most ``cuda_seq_len``)."""
    cpu_widths: Widths
    cpu_layers: int
    cpu_seq_len: int
    cpu_rows: tuple[tuple[int, ...], ...]
    cpu_bf16: bool
    """Also run the bf16-against-fp32-floor case on CPU (the dry run: the CUDA case's code path, on CPU)."""


@dataclass(frozen=True)
class MfuPlan:
    widths: Widths
    models: tuple[tuple[str, int], ...]
    """(label, decoder layers): Emu3's layer shapes, depth scaled down."""
    seq_len: int
    sample_lengths: tuple[int, int]
    """Synthetic sample lengths, uniform in [lo, hi] tokens (one keyframe of a real mixture is ~0.8k-3.9k)."""
    max_micro_batch: int
    warmup_steps: int
    timed_steps: int
    """Timed steps per search probe."""
    confirm_steps: int
    """Timed steps of the reported (largest fitting) micro-batch, measured again after the search; 0: none."""


@dataclass(frozen=True)
class MemoryPlan:
    widths: Widths
    layers: int
    seq_len: int
    micro_batch: int
    checkpointing: tuple[bool, ...]


@dataclass(frozen=True)
class ZeroResumePlan:
    stages: tuple[int, ...]
    steps: int
    """Steps of the uninterrupted run; the interrupted one checkpoints at half and resumes."""
    seq_len: int


@dataclass(frozen=True)
class TokenizerPlan:
    batch: int
    """Chunks per encode/decode call."""
    fit_steps: int
    """Optimizer/EMA steps of the default-size OmniSAT fitted on the bundled episodes (codebook sizes matter for
    speed, fit quality does not)."""


@dataclass(frozen=True)
class Plan:
    dry_run: bool
    budgets: dict[str, float]
    """Seconds per part; a part that finishes early leaves its rest to the next ones."""
    total_budget: float
    """Seconds for the whole check."""
    packed_attention: PackedAttentionPlan
    mfu: MfuPlan
    memory: MemoryPlan
    zero_resume: ZeroResumePlan
    tokenizer: TokenizerPlan
    notes: list[str] = field(default_factory=list)


def plan_for(dry_run: bool) -> Plan:
    if not dry_run:
        return Plan(
            dry_run=False,
            budgets={"environment": 30, "packed_attention": 55, "mfu": 160, "memory": 65, "zero_resume": 95,
                     "tokenizer": 50},
            total_budget=465,
            packed_attention=PackedAttentionPlan(
                cuda_widths=EMU3, cuda_layers=2, cuda_seq_len=8192,
                cuda_rows=((3100, 2500, 1600, 900), (4000, 3000, 1100)),
                cpu_widths=SMALL, cpu_layers=2, cpu_seq_len=1024, cpu_rows=((400, 300, 200, 100), (600, 350)),
                cpu_bf16=False,
            ),
            # 5 layers: 1.09e9 decoder parameters (2.60e9 with the 184,622-row embedding and head); 14: 3.05e9 (4.57e9).
            mfu=MfuPlan(EMU3, (("~1B", 5), ("~3B", 14)), seq_len=8192, sample_lengths=(800, 3900),
                        max_micro_batch=32, warmup_steps=1, timed_steps=1, confirm_steps=3),
            memory=MemoryPlan(EMU3, layers=5, seq_len=8192, micro_batch=1, checkpointing=(True, False)),
            zero_resume=ZeroResumePlan(stages=(2, 3), steps=4, seq_len=512),
            tokenizer=TokenizerPlan(batch=65_536, fit_steps=20),
        )  # fmt: skip
    return Plan(
        dry_run=True,
        budgets={"environment": 60, "packed_attention": 90, "mfu": 90, "memory": 120, "zero_resume": 240,
                 "tokenizer": 120},
        total_budget=720,
        packed_attention=PackedAttentionPlan(
            cuda_widths=TINY, cuda_layers=2, cuda_seq_len=128, cuda_rows=((50, 40, 30), (70, 45)),
            cpu_widths=TINY, cpu_layers=2, cpu_seq_len=128, cpu_rows=((50, 40, 30), (70, 45)), cpu_bf16=True,
        ),
        mfu=MfuPlan(TINY, (("tiny", 2),), seq_len=256, sample_lengths=(30, 120), max_micro_batch=2,
                    warmup_steps=1, timed_steps=1, confirm_steps=0),
        memory=MemoryPlan(TINY, layers=2, seq_len=256, micro_batch=1, checkpointing=(True,)),
        zero_resume=ZeroResumePlan(stages=(2, 3), steps=2, seq_len=512),
        tokenizer=TokenizerPlan(batch=2048, fit_steps=4),
        notes=["dry run: tiny sizes on CPU; GPU-only measurements are skipped with their reason"],
    )  # fmt: skip
