"""pi0.5 as a MOSAR policy, on transformers' stock SigLIP / PaliGemma / Gemma modules, weight-compatible
with LeRobot's pi05 checkpoints (:mod:`mosar.policy.pi05.keys`)."""

from mosar.policy.pi05.config import PI05, PI05_TINY, SIZES, Pi05Config
from mosar.policy.pi05.keys import lerobot_state_dict, load_lerobot_state_dict
from mosar.policy.pi05.modeling import ARCHITECTURE, Pi05Policy

__all__ = [
    "ARCHITECTURE",
    "PI05",
    "PI05_TINY",
    "SIZES",
    "Pi05Config",
    "Pi05Policy",
    "lerobot_state_dict",
    "load_lerobot_state_dict",
]
