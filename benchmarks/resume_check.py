"""Does a resumed run reproduce the uninterrupted one? Trains ``--iterations`` iterations of a preset
on the packaged base, then copies the run directory, points it back one iteration and resumes it in a
fresh process state (new env workers, empty caches), and prints every logged metric of the last
iteration that differs between the two (``time/*`` excluded). Exit status 1 when any differs.

    python benchmarks/resume_check.py --iterations 3            # cpu preset, full MOSAR, ~4 min on 2 cores
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from mosar.policy.checkpoint import packaged_base  # noqa: E402
from mosar.method.config import METHODS, train_preset  # noqa: E402
from mosar.method.trainer import Trainer  # noqa: E402


def train(cfg) -> list[dict]:
    tr = Trainer(cfg)
    try:
        return tr.run()
    finally:
        tr.close()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--method", default="mosar", choices=METHODS)
    ap.add_argument("--iterations", type=int, default=3, help=">= 2: the resumed run redoes the last one")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="", help="scratch directory (default: a temporary one, removed)")
    a = ap.parse_args()
    if a.iterations < 2:
        raise SystemExit(f"--iterations must be >= 2, got {a.iterations}")
    root = Path(a.out or tempfile.mkdtemp(prefix="mosar_resume_"))
    full_dir, resumed_dir = root / "uninterrupted", root / "resumed"
    for d in (full_dir, resumed_dir):
        shutil.rmtree(d, ignore_errors=True)
    cfg = train_preset(a.preset).override(
        checkpoint=str(packaged_base()),
        method=a.method,
        seed=a.seed,
        iterations=a.iterations,
        tensorboard=False,
    )
    full = train(replace(cfg, out=str(full_dir)))
    shutil.copytree(full_dir, resumed_dir)
    shutil.rmtree(resumed_dir / f"iter_{a.iterations:04d}")
    (resumed_dir / "latest").write_text(f"iter_{a.iterations - 1:04d}")
    resumed = train(replace(cfg, out=str(resumed_dir), resume=True))
    strip = lambda m: {k: v for k, v in m.items() if not k.startswith("time/")}  # noqa: E731
    x, y = strip(full[-1]), strip(resumed[-1])
    diff = sorted(k for k in x.keys() | y.keys() if x.get(k) != y.get(k))
    print(
        f"iteration {a.iterations - 1}: {len(x)} metrics, {len(diff)} differ between the uninterrupted and the resumed run"
    )
    for k in diff:
        print(f"  {k}: {x.get(k)} vs {y.get(k)}")
    if not a.out:
        shutil.rmtree(root, ignore_errors=True)
    return 1 if diff else 0


if __name__ == "__main__":
    sys.exit(main())
