"""A trained checkpoint as a policy: :class:`Policy` (``from_pretrained``, ``infer``, ``infer_batch``)."""

from omnisat_train.policy.config import EmbodimentIO, PolicyConfig, PolicyLoadError
from omnisat_train.policy.policy import Policy, PolicyOutput, resolve_pretrained_dir

__all__ = [
    "EmbodimentIO",
    "Policy",
    "PolicyConfig",
    "PolicyLoadError",
    "PolicyOutput",
    "resolve_pretrained_dir",
]
