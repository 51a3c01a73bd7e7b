"""The EMA teacher's tau on training rollouts (issue 44): per tau, the rollout success of the student (training)
prompts and of the teacher prompt pooled over the four tasks, from each run's train_metrics.jsonl.

    python results/ema_tau/table.py
"""

import json
import math
from pathlib import Path

HERE = Path(__file__).resolve().parent
TASKS = ["SauceBottlesCrate", "MustardInRightBin", "LargerObjectRaisinBoxInBin", "BowlStackingLeftOnRight"]
ENVS = 8  # per task and condition in the cpu preset: 8 teacher envs, 3 + 3 + 2 student envs


def rate(rows: list[dict], key: str, its) -> tuple[float, int]:
    vals = [r[f"{t}/{key}"] for r in rows if r["iteration"] in its for t in TASKS]
    return 100 * sum(vals) / len(vals), len(vals) * ENVS


if __name__ == "__main__":
    print("| tau | students, iterations 0-11 (se) | students, 6-11 (se) | teacher prompt, 0-11 | episodes |")
    print("|---|---|---|---|---|")
    for d in sorted(HERE.glob("t[0-9]*")):
        rows = [json.loads(line) for line in (d / "train_metrics.jsonl").read_text().splitlines()]
        (s, n), (s2, n2) = rate(rows, "r_S_raw", range(12)), rate(rows, "r_S_raw", range(6, 12))
        t, _ = rate(rows, "r_T_raw", range(12))
        se = lambda p, k: 100 * math.sqrt(p / 100 * (1 - p / 100) / k)  # noqa: E731
        print(f"| {d.name[1:]} | {s:.1f} ({se(s, n):.1f}) | {s2:.1f} ({se(s2, n2):.1f}) | {t:.1f} | {n} |")
