"""Policy checkpoints: safetensors weights + JSON config + metadata, written atomically.

The frozen MiniLM base weights are not stored (they come from the installed package); LoRA
adapters and every other parameter are. Loading a checkpoint of another architecture, or one whose
tensors do not match the config, fails with a message naming the difference. Every directory
carries ``checksums.json`` (SHA-256 of each file, written last); a truncated or corrupted file is
refused with a message naming it (``CorruptCheckpoint``), never a stack trace.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import sys
import time
from pathlib import Path

import torch

from mosar.normalize import FILE as NORMALIZATION_FILE
from mosar.normalize import load as load_normalization
from mosar import __version__
from mosar.policy.bases import base_names, packaged_base  # noqa: F401  (packaged_base re-exported)

WEIGHTS, CONFIG, META, CHECKSUMS = "model.safetensors", "config.json", "meta.json", "checksums.json"


class CorruptCheckpoint(ValueError):
    """A checkpoint file is missing, truncated or altered since it was written."""


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_checksums(directory: str | Path, names: list[str] | None = None) -> None:
    """Record the SHA-256 of ``names`` (default: every file) of ``directory`` in checksums.json."""
    d = Path(directory)
    names = names or sorted(p.name for p in d.iterdir() if p.is_file() and p.name != CHECKSUMS and ".tmp" not in p.name)
    _atomic_bytes(d / CHECKSUMS, json.dumps({n: sha256_file(d / n) for n in names}, indent=1).encode())


def policy_fingerprint(directory: str | Path) -> str:
    """SHA-256 over the files that define a policy (its weights and config; not meta.json, which carries the time
    it was saved): the same policy copied to another checkout or virtual environment has the same fingerprint."""
    d = Path(directory)
    return hashlib.sha256("".join(f"{n}:{sha256_file(d / n)}\n" for n in (CONFIG, WEIGHTS)).encode()).hexdigest()


def verify_checkpoint(directory: str | Path) -> None:
    """Raise ``CorruptCheckpoint`` naming the first file that is missing or whose hash differs from
    checksums.json. A directory without checksums.json (written before they existed) passes."""
    d = Path(directory)
    if not (d / CHECKSUMS).exists():
        return
    try:
        sums = json.loads((d / CHECKSUMS).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise CorruptCheckpoint(f"checkpoint {str(d)!r}: {CHECKSUMS} is unreadable ({e})") from None
    for name, digest in sums.items():
        if not (d / name).exists():
            raise CorruptCheckpoint(f"checkpoint {str(d)!r}: {name} is missing")
        if sha256_file(d / name) != digest:
            raise CorruptCheckpoint(
                f"checkpoint {str(d)!r}: {name} is corrupted or truncated (its SHA-256 differs from "
                f"the one recorded when it was written)"
            )


def _is_frozen_text_base(key: str) -> bool:
    return key.startswith("text.") and "lora_" not in key


def policy_state(policy) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu().contiguous() for k, v in policy.state_dict().items() if not _is_frozen_text_base(k)}


def state_digest(policy) -> str:
    """SHA-256 of the weights a checkpoint of ``policy`` would hold (``policy_state``: names, dtypes, shapes and
    bytes), computed from the policy in memory: what a server serves, whatever path it was started with."""
    h = hashlib.sha256()
    for name, t in sorted(policy_state(policy).items()):
        t = t.detach().to("cpu").contiguous()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def _atomic_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def save_policy(directory: str | Path, policy, metadata: dict | None = None) -> Path:
    """Write ``model.safetensors``, ``config.json`` (architecture + config) and ``meta.json``
    (version, time, caller's metadata such as seed and training config) into ``directory``."""
    from safetensors.torch import save

    from mosar.policy.builtin.modeling import ARCHITECTURE  # cycle: the policy packages import this module

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    _atomic_bytes(d / WEIGHTS, save(policy_state(policy)))
    meta = {"mosar_version": __version__, "saved_at": time.strftime("%Y-%m-%dT%H:%M:%S"), **(metadata or {})}
    _atomic_bytes(d / META, json.dumps(meta, indent=2, default=str).encode())
    arch = getattr(policy, "architecture", ARCHITECTURE)
    _atomic_bytes(d / CONFIG, json.dumps({"architecture": arch, "config": policy.cfg.to_dict()}, indent=2).encode())
    extra = policy.extra_files() if hasattr(policy, "extra_files") else {}  # e.g. pi0.5's tokenizer.json
    norm = getattr(policy, "normalization", None)  # the state / action statistics it acts with (LeRobot's)
    if norm is not None:
        extra[NORMALIZATION_FILE] = json.dumps(norm.to_dict(), indent=1).encode()
    for name, data in extra.items():
        _atomic_bytes(d / name, data)
    write_checksums(d, [WEIGHTS, CONFIG, META, *extra])
    return d


def read_metadata(directory: str | Path) -> dict:
    p = Path(directory) / META
    return json.loads(p.read_text()) if p.exists() else {}


def read_pointer(pointer: Path) -> str | None:
    """The iteration a run's ``latest`` file names (``iter_NNNN``), or None when it is missing or holds
    anything else (garbage, a torn write): the caller falls back to the newest kept iteration."""
    try:
        name = pointer.read_bytes().decode("ascii").strip()
    except (OSError, UnicodeDecodeError):
        return None
    return name if re.fullmatch(r"iter_\d{4,}", name) else None


_ANNOUNCED: set[str] = set()


def resolve_checkpoint(path: str | Path) -> Path:
    """A policy directory from what a user may pass: the directory itself, a ``mosar train`` run
    directory (its ``latest`` iteration) or that run's ``latest`` pointer file. An unreadable ``latest``
    falls back, with a message, to the newest ``iter_*`` directory. A bare name (no ``/``, no leading ``.``)
    that names no path here but a packaged base (``mosar.policy.bases``: ``base``, ``base-v9a``, ``base-v4``) is that
    packaged base, with a message, so that ``--checkpoint base-v4`` works in any directory and from an installed
    wheel."""
    d = Path(path)
    bare = isinstance(path, str) and "/" not in path and not path.startswith(".")
    if bare and not d.exists() and (shipped := packaged_base(path)) is not None:
        if path not in _ANNOUNCED:  # once per process, however often the name is resolved
            _ANNOUNCED.add(path)
            print(f"mosar: no {path!r} here; using the packaged base {str(shipped)!r}", file=sys.stderr)
        return shipped
    if d.is_file() and d.name == "latest":
        d = d.parent
    if d.is_dir() and not (d / WEIGHTS).exists() and (d / "latest").is_file():
        name = read_pointer(d / "latest")
        if name is None:
            kept = sorted(p for p in d.glob("iter_*") if p.is_dir())
            if not kept:
                raise CorruptCheckpoint(f"{str(d / 'latest')!r} names no iteration and {str(d)!r} keeps none")
            print(
                f"mosar: {str(d / 'latest')!r} is unreadable; using the newest kept iteration {kept[-1].name}",
                file=sys.stderr,
            )
            return kept[-1]
        return d / name
    return d


def read_weights(directory: str | Path, map_location: str = "cpu") -> dict[str, torch.Tensor]:
    """A checkpoint's tensors; a file safetensors cannot read (truncated, garbage) raises
    ``CorruptCheckpoint`` naming it, whether or not the directory has checksums.json."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(directory) / WEIGHTS
    try:
        return load_file(str(path), device=map_location)
    except (SafetensorError, OSError, ValueError) as e:
        raise CorruptCheckpoint(
            f"checkpoint {str(Path(directory))!r}: {WEIGHTS} cannot be read, truncated or corrupted "
            f"({type(e).__name__}: {str(e)[:80]})"
        ) from None


def load_policy(directory: str | Path, map_location: str = "cpu"):
    """Load a built-in VLA checkpoint (a policy directory, or a training run's latest iteration);
    clear errors for a missing path or another architecture."""
    from mosar.policy import builtin, pi05  # cycle

    d = resolve_checkpoint(directory)
    if not (d / CONFIG).exists() or not (d / WEIGHTS).exists():
        raise FileNotFoundError(
            f"no policy checkpoint at {str(d)!r} (expected {CONFIG} and {WEIGHTS}; "
            f"packaged bases: {', '.join(base_names())})"
        )
    verify_checkpoint(d)
    info = json.loads((d / CONFIG).read_text())
    if not isinstance(info, dict) or not isinstance(info.get("config"), dict):
        raise ValueError(f"{str(d / CONFIG)!r} is not a policy config (a JSON object with 'architecture' and 'config')")
    arch = info.get("architecture")
    try:  # a wrong type or an out-of-range size: one line naming the file and the field, before any weights load
        if arch == builtin.ARCHITECTURE:
            cfg = builtin.BuiltinVLAConfig.from_dict(info["config"])
        elif arch == pi05.ARCHITECTURE:
            cfg = pi05.Pi05Config.from_dict(info["config"])
    except (ValueError, TypeError) as e:
        raise ValueError(f"{str(d / CONFIG)!r}: {e}") from None
    if arch == builtin.ARCHITECTURE:
        policy = builtin.BuiltinVLA(cfg)
    elif arch == pi05.ARCHITECTURE:
        policy = pi05.Pi05Policy(cfg, tokenizer=d)
    else:
        raise ValueError(
            f"checkpoint {str(d)!r} has architecture {arch!r}; this version loads "
            f"{builtin.ARCHITECTURE!r} and {pi05.ARCHITECTURE!r}"
        )
    load_matching_state(policy, read_weights(d, map_location), d)
    policy.normalization = load_normalization(d)  # None: the policy acts in the env's own units
    return policy


def load_matching_state(policy, state: dict[str, torch.Tensor], source: str | Path) -> None:
    """Load ``state`` into ``policy`` only if it holds exactly the tensors ``policy_state`` saves (the frozen
    pretrained text encoder is not among them: it comes with the package), each of its shape; otherwise a
    ``ValueError`` naming ``source`` and the first offending keys."""
    expected = policy_state(policy)
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    bad_shape = sorted(k for k in set(state) & set(expected) if state[k].shape != expected[k].shape)
    if missing or unexpected or bad_shape:
        raise ValueError(
            f"checkpoint {str(source)!r} does not match its config: missing {missing[:5]}, unexpected {unexpected[:5]}, "
            f"wrong shape {bad_shape[:5]}"
        )
    policy.load_state_dict(state, strict=False)  # strict=False only for the text encoder's frozen base, checked above
