"""GPU validation in one command: everything that has never run on a GPU, checked in one short run.

    bash launch/gpu_check.sh OUT            # on the GPU machine (installs the carried wheels first)
    python -m benchmarks.gpu_check --out OUT [--dry-run]

Parts (one module each, each run in its own subprocess with its own time budget, so a crash, an OOM or a hang in
one is recorded as that part's failure and the others still run):

* ``environment``       versions, the GPU, its peak bf16 FLOP/s, the attention path the check uses.
* ``packed_attention``  a packed batch (several samples per row, block-causal) gives the per-token loss of every
                        sample run alone: CPU fp32 (sdpa, eager), CUDA bf16 (sdpa with the 4-D mask, flash varlen
                        when flash-attn is installed) against a bf16-vs-fp32 noise floor; a leaking mask must fail.
* ``mfu``               Emu3-width decoders of ~1B and ~3B decoder parameters, bf16, packed 8k rows, activation
                        checkpointing off/on: the largest micro-batch that fits, tokens/s and MFU by the project's
                        FLOP accounting.
* ``memory``            launch/README.md's memory arithmetic as one function, against ``max_memory_allocated`` of
                        ZeRO-2 on one GPU and of every ``mfu`` run.
* ``zero_resume``       DeepSpeed ZeRO-2 (then ZeRO-3) through the trainer: N steps, checkpoint, resume, the loss
                        trace identical to an uninterrupted run.
* ``tokenizer``         OmniSAT encode/decode chunks/s at batch 65k on CPU and CUDA, and whether the ids agree.

``--dry-run`` runs the same code at tiny sizes on CPU in about a minute (CI does, so the GPU run cannot fail on an
import or a path). Results: ``OUT/gpu_check.json`` and ``OUT/gpu_check.md``; the parts' logs stay in the work dir.
"""
