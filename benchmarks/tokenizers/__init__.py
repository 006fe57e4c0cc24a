"""Tokenizer benchmark: OmniSAT vs FAST, BEAST and per-value binning on the dev datasets.

    .venv/bin/python -m benchmarks.tokenizers --quick          # CI-sized, < 5 min on 2 cores
    .venv/bin/python -m benchmarks.tokenizers                  # full sweeps (long: OmniSAT fits dominate)
    .venv/bin/python -m benchmarks.tokenizers --root PATH      # dev data (default: ../shared/data, else tests/data)
    .venv/bin/python -m benchmarks.tokenizers --sweeps klt --methods omnisat   # the KLT quantizer's fronts
    .venv/bin/python -m benchmarks.tokenizers --datasets robosuite --sweeps throughput   # default environment

Run it as a module from the repository root (where ``benchmarks`` is importable). The package: ``data`` (the
datasets and their split), ``measure`` (one record per fitted tokenizer), ``methods`` (the grids, the fits and the
runs of each sweep), ``report`` (tables, fronts, plots, the result files), ``__main__`` (the command line).

Per dataset: split by source episode (90/10, at least one test source; both arms of a handover demo together),
chunks of ``T`` steps at the dataset's rate with a stated stride, every method fit on the train split only and
measured on the test chunks. All MAEs are in ONE normalization per dataset (train-split 1st/99th percentiles -> +-1,
not clipped), so methods with different internal stats compare on the same scale. Writes
``benchmarks/results/tokenizers.json`` (list of records), ``tokenizers.md`` (a table per dataset) and
``tokenizers_<dataset>.png`` (Pareto: values per token vs MAE, log-log, each family's front drawn; only the front
points and the presets labelled, a label that would overlap a placed one left out). Matched-error tables at T = 30
and at each dataset's natural chunk length (1 s, from the horizon sweep), with OmniSAT / FAST and OmniSAT / BEAST
ratio rows.
"""
