from mosar.policy.builtin.config import BuiltinVLAConfig
from mosar.policy.builtin.modeling import ARCHITECTURE, BuiltinVLA, at_resolution

__all__ = ["ARCHITECTURE", "BuiltinVLA", "BuiltinVLAConfig", "at_resolution"]
