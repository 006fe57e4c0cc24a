"""The package's public names resolve, and the tokenizer stays importable without the training stack."""

import subprocess
import sys

import omnisat_train


def test_every_export_resolves():
    for name in omnisat_train.__all__:
        assert getattr(omnisat_train, name) is not None, name


def test_tokenizer_import_is_light():
    code = "import sys, omnisat_train; omnisat_train.OmniSATTokenizer; print('transformers' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "False"
