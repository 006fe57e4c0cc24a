"""Speed, memory and quality targets, measured: each benchmark writes ``<name>.json`` and ``<name>.md`` (and its
plots) into ``benchmarks/results/``. Run them as modules from the repository root, ``python -m benchmarks.<name>``:

* ``tokenizers``: OmniSAT vs FAST, BEAST and binning on the dev datasets (tokens, error, encode/decode rates).
* ``ar_efficiency``: the training loop with each action tokenizer (step time, samples per step, decoded MAE).
* ``loader``: the packed mixture loader's token rate against what an 8.5B decoder consumes on one H100.
* ``packing``: packing efficiency at 8192 tokens on samples shaped like real ones.
* ``mixing_backends``: webdataset, ``datasets`` and the indexed mixture as the embodiment mixer.
* ``activation_memory``: bytes autograd keeps per token for Emu3 8.5B training.

``common`` is what they share: run metadata (commit, machine, load) and atomic result files.
"""
