"""Small real fixtures that run anywhere: the bundled smoke episodes (``data/``), a tiny random Emu3 VQ-VAE and
text tokenizer, and the cached build of everything the CPU smoke recipe trains on (:mod:`.build`)."""

from pathlib import Path

#: The bundled real episodes (package data, so a wheel install has them too); each folder has a README with the
#: source and license.
DATA_DIR = Path(__file__).resolve().parent / "data"
