"""A damaged OmniSAT tokenizer directory: every load error names the file and what is wrong with it."""

import json
import re
import shutil
import warnings

import numpy as np
import pytest
from safetensors.torch import load_file, save_file

from omnisat_train.tokenizer.artifacts import TokenizerFileError
from omnisat_train.tokenizer.omnisat import OmniSATTokenizer

FILES = ("tokenizer_config.json", "norm_stats.json", "codebooks.safetensors", "bpe.json")


def _garbage(b: bytes) -> bytes:
    return np.random.default_rng(0).integers(0, 256, len(b), dtype=np.uint8).tobytes()


def _bad_utf8(b: bytes) -> bytes:
    return b[:40] + b"\xff\xfe\xc3" + b[40:]


CORRUPTIONS = {"truncated": lambda b: b[: len(b) // 2], "garbage": _garbage, "invalid_utf8": _bad_utf8}


@pytest.fixture(scope="module")
def saved(panda_tok, tmp_path_factory):
    path = tmp_path_factory.mktemp("omnisat") / "tok"
    panda_tok.save_pretrained(path)
    return path


@pytest.fixture
def copy(saved, tmp_path):
    out = tmp_path / "tok"
    shutil.copytree(saved, out)
    return out


@pytest.mark.parametrize("corruption", sorted(CORRUPTIONS))
@pytest.mark.parametrize("name", FILES)
def test_corrupt_file_is_named(copy, name, corruption):
    f = copy / name
    f.write_bytes(CORRUPTIONS[corruption](f.read_bytes()))
    with pytest.raises(TokenizerFileError) as e:
        OmniSATTokenizer.from_pretrained(copy)
    assert str(e.value).startswith(f"{f}: "), e.value
    assert any(w in str(e.value) for w in ("corrupt", "malformed")), e.value


def _edit_json(path, edit):
    d = json.loads(path.read_text())
    edit(d)
    path.write_text(json.dumps(d))


@pytest.mark.parametrize(
    ("name", "edit", "what"),
    [
        ("tokenizer_config.json", lambda d: d.pop("layouts"), "missing key 'layouts'"),
        ("tokenizer_config.json", lambda d: d.pop("config"), "missing key 'config'"),
        ("tokenizer_config.json", lambda d: d["layouts"]["panda"].pop("dim"), "missing key 'dim'"),
        ("norm_stats.json", lambda d: d["panda"].pop("q01"), "missing key 'q01'"),
        ("norm_stats.json", lambda d: d["panda"].update(q99=[1.0, 2.0]), "arrays of different lengths"),
        ("norm_stats.json", lambda d: d.pop("panda"), "name different embodiments"),
        ("bpe.json", lambda d: d.pop("model"), "malformed BPE model"),
    ],
)
def test_missing_or_wrong_key_is_named(copy, name, edit, what):
    _edit_json(copy / name, edit)
    with pytest.raises(TokenizerFileError, match=what) as e:
        OmniSATTokenizer.from_pretrained(copy)
    assert str(e.value).startswith(f"{copy / name}: "), e.value


def test_missing_or_misshapen_tensor_is_named(copy):
    f = copy / "codebooks.safetensors"
    tensors = load_file(f)
    name = next(k for k in tensors if k.endswith("codebooks"))
    save_file({k: v for k, v in tensors.items() if k != name}, f)
    with pytest.raises(
        TokenizerFileError, match=rf"(?s)^{re.escape(str(f))}: malformed codebooks .*Missing key.*{name}"
    ):
        OmniSATTokenizer.from_pretrained(copy)
    save_file({**tensors, name: tensors[name][:, :3].contiguous()}, f)
    with pytest.raises(
        TokenizerFileError, match=rf"(?s)^{re.escape(str(f))}: malformed codebooks .*size mismatch"
    ):
        OmniSATTokenizer.from_pretrained(copy)


def test_missing_file_is_named(copy):
    (copy / "bpe.json").unlink()
    with pytest.raises(FileNotFoundError, match=r"missing \['bpe.json'\]"):
        OmniSATTokenizer.from_pretrained(copy)


@pytest.mark.parametrize("corruption", sorted(CORRUPTIONS))
def test_corrupt_fit_report_warns_and_loads(copy, panda_tok, panda_chunks, corruption):
    """The fit report is optional (not part of the id mapping): a damaged one is skipped with a warning."""
    f = copy / "fit_report.json"
    f.write_bytes(CORRUPTIONS[corruption](f.read_bytes()))
    with pytest.warns(UserWarning, match=rf"^{re.escape(str(f))}: .*loading without it"):
        tok = OmniSATTokenizer.from_pretrained(copy)
    assert tok.fit_report == {} and tok.content_hash == panda_tok.content_hash
    assert tok.encode(panda_chunks, "panda") == panda_tok.encode(panda_chunks, "panda")
    f.unlink()  # absent: no warning at all
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert OmniSATTokenizer.from_pretrained(copy).fit_report == {}
