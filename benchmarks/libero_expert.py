"""The scripted LIBERO expert's success per task over the stored initial states (mosar.envs.libero_expert), run in
LIBERO's own interpreter (.venv-libero) from this venv; writes OUT/expert.json.

Usage: .venv/bin/python benchmarks/libero_expert.py [--benchmark libero_object] [--states 50] [--out runs/libero_expert]
Target (issue 46): >= 90 % on each task of libero_object over its 50 stored initial states.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from mosar.envs.foreign import foreign_env
from mosar.envs.libero import libero_python
from mosar.io import write_json_atomic


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--benchmark", default="libero_object")
    p.add_argument("--states", type=int, default=50)
    p.add_argument("--tasks", type=int, nargs="*", default=None)
    p.add_argument("--out", default="runs/libero_expert")
    a = p.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    cmd = [
        str(libero_python()),
        "-m",
        "mosar.envs.libero_expert",
        "--benchmark",
        a.benchmark,
        "--states",
        str(a.states),
    ]
    if a.tasks is not None:
        cmd += ["--tasks", *map(str, a.tasks)]
    env = foreign_env()
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    result = None
    for line in proc.stdout:  # the per-task lines as they come
        if line.startswith("MOSAR-EXPERT"):
            result = json.loads(line[len("MOSAR-EXPERT") :])
        elif not line.startswith("[info]"):
            print(line, end="", flush=True)
    if proc.wait() or result is None:
        sys.exit(f"the expert run failed (exit {proc.returncode})")
    rates = {t: r["successes"] / r["episodes"] for t, r in result.items()}
    write_json_atomic(out / "expert.json", {"benchmark": a.benchmark, "states": a.states, "tasks": result})
    worst = min(rates.values())
    print(f"lowest task {100 * worst:.0f} %: target >= 90 % on each task {'met' if worst >= 0.9 else 'NOT met'}")


if __name__ == "__main__":
    main()
