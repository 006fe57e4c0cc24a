"""The plugin core: the action vocabulary in a Hugging Face decoder, the Emu3 image layout, interleaved samples,
packing, the per-type per-embodiment loss, and structured generation. Depends on the tokenizer only."""
