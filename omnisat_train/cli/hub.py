"""``push_to_hub`` and ``omnisat-train push DIR REPO_ID``: upload a tokenizer or checkpoint directory to the Hub.

Only a complete artifact goes up: a tokenizer directory (``tokenizer_config.json`` + model card) or a checkpoint's
``pretrained_model/`` (``omnisat_checkpoint.json`` manifest + model card). A half-written directory (a ``.tmp-``
temp of the atomic writers, or one missing its card or manifest) is refused, so a crash mid-save never publishes
broken weights. Of a checkpoint directory (``<run>/checkpoints/<step>``) only ``pretrained_model/`` is uploaded:
``training_state/`` (optimizer moments, RNG, data position) is for resuming, big, and stays local unless asked.
"""

from __future__ import annotations

import argparse
import os
import shlex
from pathlib import Path
from typing import Any

from omnisat_train.cli.dataset import CLIError

CARD_FILE = "README.md"
TOKENIZER_CONFIG = "tokenizer_config.json"
MANIFEST = "omnisat_checkpoint.json"
PRETRAINED_MODEL = "pretrained_model"
TRAINING_STATE = "training_state"


def artifact_kind(directory: Path, *, include_training_state: bool = False) -> str:
    """``tokenizer`` / ``pretrained_model`` / ``checkpoint``; a :class:`CLIError` for anything incomplete."""
    if not directory.is_dir():
        raise CLIError(f"{directory}: no such directory")
    if directory.name.startswith((".tmp-", ".tmp")) or any(p.name.startswith(".tmp") for p in directory.iterdir()):
        raise CLIError(f"{directory}: a partial write (a .tmp- directory is in it or it is one); not uploaded")
    if (directory / PRETRAINED_MODEL).is_dir():
        artifact_kind(directory / PRETRAINED_MODEL)
        if include_training_state and not (directory / TRAINING_STATE / "progress.json").is_file():
            raise CLIError(f"{directory}: training_state/ is incomplete (no progress.json)")
        return "checkpoint"
    if (directory / MANIFEST).is_file():
        kind = "pretrained_model"
    elif (directory / TOKENIZER_CONFIG).is_file():
        kind = "tokenizer"
    else:
        raise CLIError(f"{directory}: not an omnisat-train artifact (no {TOKENIZER_CONFIG} or {MANIFEST})")
    if not (directory / CARD_FILE).is_file():
        raise CLIError(f"{directory}: no model card ({CARD_FILE}); save it again with this version to write one")
    if kind == "tokenizer":
        from omnisat_train.tokenizer.registry import load_action_tokenizer

        try:
            load_action_tokenizer(directory)  # checks every file and the content hash
        except (OSError, ValueError) as e:
            raise CLIError(f"{directory}: does not load as an action tokenizer ({e})") from e
    return kind


def push_to_hub(local_dir: str | os.PathLike, repo_id: str, *, token: str | None = None, private: bool = False,
                commit_message: str | None = None, include_training_state: bool = False) -> Any:  # fmt: skip
    """Create ``repo_id`` (a model repo; fine if it exists) and upload the artifact in ``local_dir``.

    Returns ``upload_folder``'s commit info. A checkpoint directory uploads its ``pretrained_model/`` contents at
    the repo root (``training_state/`` too, under its name, only with ``include_training_state``).
    """
    from huggingface_hub import HfApi

    directory = Path(local_dir)
    kind = artifact_kind(directory, include_training_state=include_training_state)
    api = HfApi(token=token)
    api.create_repo(repo_id, repo_type="model", private=private, exist_ok=True)
    message = commit_message or f"Upload omnisat-train {kind.replace('_', ' ')}"
    if kind != "checkpoint":
        return api.upload_folder(repo_id=repo_id, folder_path=str(directory), repo_type="model",
                                 commit_message=message)  # fmt: skip
    info = api.upload_folder(repo_id=repo_id, folder_path=str(directory / PRETRAINED_MODEL), repo_type="model",
                             commit_message=message)  # fmt: skip
    if include_training_state:
        info = api.upload_folder(repo_id=repo_id, folder_path=str(directory / TRAINING_STATE),
                                 path_in_repo=TRAINING_STATE, repo_type="model",
                                 commit_message=f"{message} (training state)")  # fmt: skip
    return info


def add_parser(sub: Any) -> None:
    p = sub.add_parser("push", help="upload a tokenizer or checkpoint directory to the Hugging Face Hub")
    p.add_argument("directory", type=Path, help="tokenizer dir, checkpoint dir or pretrained_model/")
    p.add_argument("repo_id", help="e.g. your-name/omnisat-panda")
    p.add_argument("--private", action="store_true")
    p.add_argument("--message", help="commit message")
    p.add_argument("--include-training-state", action="store_true", help="also upload training_state/ (resume)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    info = push_to_hub(args.directory, args.repo_id, private=args.private, commit_message=args.message,
                       include_training_state=args.include_training_state)  # fmt: skip
    print(f"uploaded {args.directory} to {getattr(info, 'commit_url', None) or args.repo_id}")
    print("load it: " + shlex.join(["huggingface-cli", "download", args.repo_id, "--local-dir", "DIR"]))
    return 0
