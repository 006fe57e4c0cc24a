"""AR efficiency: the real training loop with OmniSAT, FAST, BEAST and binning action tokens.

    .venv/bin/python -m benchmarks.ar_efficiency --quick        # < 5 min on 2 cores: *_quick.{json,md,png}
    .venv/bin/python -m benchmarks.ar_efficiency                # the full CPU run: ar_efficiency.{json,md,png}
    .venv/bin/python -m benchmarks.ar_efficiency --mode gpu     # the same run with a larger decoder, on a GPU
    .venv/bin/python -m benchmarks.ar_efficiency --smoke-test --out DIR   # 2 tokenizers x 2 steps (the test)
    .venv/bin/python -m benchmarks.ar_efficiency --render benchmarks/results/ar_efficiency.json  # table + plots again

Run it as a module from the repository root (where ``benchmarks`` is importable). The package:
``config`` (the modes and the one recipe), ``data`` (the held-back split and the tokenizer fits), ``run`` (the
training runs and the round-robin timing), ``summary`` (medians, ratios, steps to target, the paper's targets),
``report`` (tables, plots, the result files), ``__main__`` (the command line).

What is compared. Every tokenizer goes through :func:`omnisat_train.training.trainer.train` (the loop of
``recipes/emu3_finetune.py``, not a copy) with one resolved recipe that differs only in ``run_name``: same model
sizes and seed, same data (the bundled real episodes of ``data/smoke``: Bridge WidowX with camera frames as
``robot``, MediaPipe hand keypoints as ``human``, mixed 4:1), same held-back episodes (the loop's own
:func:`~omnisat_train.training.data.split_holdout`), same loader seed and so the same episode draws in the same order,
same optimizer and schedule. The action tokenizer is the only variable: OmniSAT (``preset(...)`` as it stands,
chunk lengths set to the data's), FAST (scale 10), BEAST (defaults), binning (256 bins), each fit on the same
training episodes; the loop gives the model each one's vocabulary through ``add_action_tokens``. Baselines are
one-embodiment tokenizers, so each embodiment gets its own fit behind
:class:`~omnisat_train.tokenizer.baselines.multi.PerEmbodimentTokenizer` (bins shared across embodiments, FAST's BPE ranges
disjoint).

A step is what the loop calls a step: ``global_batch_size`` packed rows of ``seq_len`` tokens. With packing, a
step's compute is nearly fixed and the *number of samples* in it is what a shorter action code buys; the paper's
"seconds per batch of 256 samples" corresponds to ``s_per_chunk`` here (step time / action chunks trained in the
step), reported beside the step time, both as ratios to OmniSAT's in the same run.

Decoded-action MAE: the loop's evaluation on the held-back episodes (generation constrained to action ids, the
tokenizer's relaxed decode, original units, invalid packets counted and kept in the MAE). "Steps to a fixed MAE":
the first evaluation whose MAE is at most ``mae_target_fraction`` x the MAE of the constant predictor (the
training actions' per-DoF median) on the same held-back chunks, per embodiment.
"""
