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


def test_the_surface_is_what_a_user_types():
    assert len(omnisat_train.__all__) <= 20
    assert {"OmniSATTokenizer", "add_action_tokens", "train", "get_config", "load_action_tokenizer"} <= set(
        omnisat_train.__all__
    )
