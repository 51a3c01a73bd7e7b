"""What produced an evaluation's episodes, so that a resumed ``mosar eval`` (and the study's and the
demo's evaluations, which go through it) never reports one policy's kept episodes under another's name.

The identity is the checkpoint's content (SHA-256 of its weights and config, not its path; a server's
metadata with the served weights' SHA-256), the prompt file's content (when one is given), the
sampler, the Euler steps N, the open-loop horizon, the suite version and the episode time limit. It is
written to ``identity.json`` beside ``episodes.csv`` before the first episode runs; a later call into
the same directory with another identity is refused with one line naming what differs (refused, not
overwritten: the kept episodes may be the only copy of hours of work).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from mosar.io import write_json_atomic
from mosar.policy.checkpoint import CONFIG, WEIGHTS, sha256_file

IDENTITY = "identity.json"


def checkpoint_digest(directory: str | Path) -> str:
    """SHA-256 over a checkpoint's weights and config files (what it computes, not where it lies)."""
    d = Path(directory)
    return hashlib.sha256((sha256_file(d / WEIGHTS) + sha256_file(d / CONFIG)).encode()).hexdigest()


#: what a key added after identities were first written meant before it existed (an older identity.json lacks it)
IDENTITY_DEFAULTS = {"prompts": None}
#: keys set only by some calls (the prompt file, by the ``prompts`` protocol): unset on one side is no difference,
#: and the first call that sets one records it, so a second prompt file into the same directory is refused
SET_ONCE = ("prompts",)


def prompts_digest(path: str | Path | None) -> str | None:
    """SHA-256 of a prompt file's bytes (``None``: the built-in prompt pools)."""
    return None if path is None else hashlib.sha256(Path(path).read_bytes()).hexdigest()


def eval_identity(
    policy_digest: str,
    sampler: str,
    num_steps: int,
    open_loop_steps: int,
    suite: str,
    time_limit: int,
    prompts: str | None = None,
) -> dict:
    return {
        "policy": policy_digest,
        "sampler": sampler,
        "num_steps": int(num_steps),
        "open_loop_steps": int(open_loop_steps),
        "suite": suite,
        "time_limit": int(time_limit),
        "prompts": prompts,
    }


def check_identity(out_dir: Path, identity: dict, has_episodes: bool, legacy_match: bool = False) -> None:
    """Refuse ``out_dir`` when it holds another evaluation's episodes; else record ``identity`` there.
    A directory from before identities were written (episodes, no identity.json) is accepted only when
    the caller found that its summary.json names the same checkpoint, N, horizon and sampler
    (``legacy_match``)."""
    path = out_dir / IDENTITY
    if path.exists():
        try:
            kept = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ValueError(
                f"{str(path)!r} is not an evaluation identity ({e}); remove it or choose another --out"
            ) from None
        if not isinstance(kept, dict):
            raise ValueError(
                f"{str(path)!r} is not an evaluation identity (a JSON object); remove it or choose another --out"
            )
        kept = {**IDENTITY_DEFAULTS, **kept}
        unset = lambda k: k in SET_ONCE and (identity.get(k) is None or kept.get(k) is None)  # noqa: E731
        diff = sorted(k for k in identity.keys() | kept.keys() if identity.get(k) != kept.get(k) and not unset(k))
        if diff:
            raise ValueError(
                f"{str(out_dir)!r} holds episodes of another evaluation (it differs in {', '.join(diff)}: "
                + "; ".join(f"{k} {kept.get(k)!r} there, {identity.get(k)!r} now" for k in diff[:3])
                + "); choose another --out"
            )
        merged = {**kept, **{k: identity[k] for k in SET_ONCE if kept.get(k) is None and identity.get(k) is not None}}
        if merged != kept:
            write_json_atomic(path, merged)
        return
    if has_episodes and not legacy_match:
        raise ValueError(
            f"{str(out_dir)!r} holds episodes of an evaluation that recorded no identity and whose "
            f"summary.json names another checkpoint or setting; choose another --out"
        )
    write_json_atomic(path, identity)
