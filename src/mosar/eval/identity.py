"""What produced an evaluation's episodes, so that a resumed ``mosar eval`` (and the study's and the
demo's evaluations, which go through it) never reports one policy's kept episodes under another's name.

The identity is the checkpoint's content (SHA-256 of its weights and config, not its path), the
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


def eval_identity(policy_digest: str, sampler: str, num_steps: int, open_loop_steps: int, suite: str,
                  time_limit: int) -> dict:
    return {"policy": policy_digest, "sampler": sampler, "num_steps": int(num_steps), "open_loop_steps": int(open_loop_steps),
            "suite": suite, "time_limit": int(time_limit)}


def check_identity(out_dir: Path, identity: dict, has_episodes: bool, legacy_match: bool = False) -> None:
    """Refuse ``out_dir`` when it holds another evaluation's episodes; else record ``identity`` there.
    A directory from before identities were written (episodes, no identity.json) is accepted only when
    the caller found that its summary.json names the same checkpoint, N, horizon and sampler
    (``legacy_match``)."""
    path = out_dir / IDENTITY
    if path.exists():
        kept = json.loads(path.read_text())
        diff = sorted(k for k in identity.keys() | kept.keys() if identity.get(k) != kept.get(k))
        if diff:
            raise ValueError(f"{str(out_dir)!r} holds episodes of another evaluation (it differs in {', '.join(diff)}: "
                             + "; ".join(f"{k} {kept.get(k)!r} there, {identity.get(k)!r} now" for k in diff[:3])
                             + "); choose another --out")
        return
    if has_episodes and not legacy_match:
        raise ValueError(f"{str(out_dir)!r} holds episodes of an evaluation that recorded no identity and whose "
                         f"summary.json names another checkpoint or setting; choose another --out")
    write_json_atomic(path, identity)
