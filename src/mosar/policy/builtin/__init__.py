from mosar.policy.builtin.config import BuiltinVLAConfig
from mosar.policy.builtin.modeling import ARCHITECTURE, BuiltinVLA

__all__ = ["ARCHITECTURE", "BuiltinVLA", "BuiltinVLAConfig"]
