"""MOSAR: multi-student on-policy self-distillation with alternating RL for flow-matching VLAs."""

import os

__version__ = "0.1.0"

# Idle OpenMP threads sleep instead of spin-waiting. Beside another torch job on 2 cores a training iteration
# took 4.25x its idle time with OpenMP's default policy and 1.85x with this one, at no measured idle cost
# (results/contention). Only where the user chose no policy (MOSAR_OMP_DEFAULT=1 leaves OpenMP's own), and only
# if torch has not loaded yet: it reads the variable once, when it starts.
if "OMP_WAIT_POLICY" not in os.environ and os.environ.get("MOSAR_OMP_DEFAULT") != "1":
    os.environ["OMP_WAIT_POLICY"] = "PASSIVE"
