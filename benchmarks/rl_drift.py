"""Why a PPO step at 1e-5 breaks the built-in VLA whatever the advantage's sign (issue 12, part 3).

One rollout batch of the packaged base (one task, its teacher prompt, PPO's sampler), then, from the
same parameters and optimizer state each time, E x minibatch PPO steps with each parameter subset
trainable and with the true, negated or random advantages. Printed side by side: the drift of the
deterministic Euler chunk on the batch's observations (what evaluation sees), the change of the
stochastic step's mean (what the PPO ratio sees), the clip fraction and the mean |log ratio|.

    python benchmarks/rl_drift.py --task MustardInRightBin --lr 1e-5
"""

from __future__ import annotations

import argparse
import os
import time

import torch

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from mosar.flow.sampling import euler_sample, sde_mean_std, transition_logprob  # noqa: E402
from mosar.method.config import CPU_TRAIN  # noqa: E402
from mosar.method.drift import action_drift  # noqa: E402
from mosar.method.optim import Optimizers  # noqa: E402
from mosar.method.trainer import Trainer  # noqa: E402
from mosar.rl.advantages import normalize_advantages  # noqa: E402

SUBSETS = {
    "all (lora+prefix+expert)": ("language_lora", "prefix", "expert"),
    "expert only": ("expert",),
    "lora+expert (prefix frozen)": ("language_lora", "expert"),
    "prefix only": ("prefix",),
    "lora only": ("language_lora",),
}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--task", default="MustardInRightBin")
    ap.add_argument("--envs", type=int, default=32)
    ap.add_argument("--lr", type=float, default=1e-5)
    ap.add_argument("--steps", type=int, default=8, help="PPO steps (epochs x minibatches of one iteration)")
    ap.add_argument("--checkpoint", default="src/mosar/data/base")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    cfg = CPU_TRAIN.override(
        method="ppo",
        tasks=(args.task,),
        envs_per_task=args.envs,
        rl_prompts="teacher",
        checkpoint=args.checkpoint,
        out="/tmp/rl_drift",
        baseline_lr=args.lr,
        tensorboard=False,
        seed=args.seed,
        value_loss_coef=0.0,
    )
    tr = Trainer(cfg, progress=False)
    t0 = time.perf_counter()
    try:
        _, _, raw, _, batch = tr.collect()
    finally:
        tr.envs.close()
    print(
        f"{args.task}: {len(batch)} samples from {args.envs} episodes, rollout success {raw['success'].mean():.2f} "
        f"({time.perf_counter() - t0:.0f} s)"
    )
    pol = tr.policy
    start = {k: v.detach().clone() for k, v in pol.state_dict().items()}
    groups = pol.parameter_groups()
    x1 = torch.randn((len(batch), tr.H, tr.D), generator=torch.Generator().manual_seed(1))
    N, nu = cfg.rollout.num_denoise_steps, cfg.rollout.noise_level

    @torch.no_grad()
    def views():
        prefix = pol.encode_prefix(batch.vision, batch.state, batch.prompts)
        field = lambda x, t: pol.velocity(prefix, x, t)
        mean, _ = sde_mean_std(batch.x_t, field(batch.x_t, batch.t), batch.t, 1.0 / N, nu)
        return euler_sample(field, x1, N), mean

    a0, mu0 = views()
    true_adv = batch.actor_adv.clone()
    rand_adv = normalize_advantages(torch.randn(true_adv.shape, generator=torch.Generator().manual_seed(2)))
    print(f"\n{args.steps} PPO steps at lr {args.lr:g} from the same start each time\n")
    print(
        f"{'trainable':30s} {'advantage':9s} {'Euler-chunk drift':>17s} {'RMS':>6s} {'ratio-mean shift':>16s} {'clip frac':>9s} {'|log ratio|':>11s}"
    )
    for name, subset in SUBSETS.items():
        for adv_name, adv in (("true", true_adv), ("negated", -true_adv), ("random", rand_adv)):
            pol.load_state_dict(start)
            for g, params in groups.items():
                for p in params:
                    p.requires_grad_(g in subset)
            tr.optim = Optimizers(tr.cfg, pol)
            tr.optim.set_rates(tr.iteration, tr.scale)
            batch.actor_adv = adv
            gen = torch.Generator().manual_seed(3)
            for step in range(args.steps):
                mb = torch.randperm(len(batch), generator=gen)[: len(batch) // cfg.rl.num_minibatches]
                tr.rl_step(batch, mb, first=False)
            a1, mu1 = views()
            with torch.no_grad():
                prefix = pol.encode_prefix(batch.vision, batch.state, batch.prompts)
                logp = transition_logprob(
                    lambda x, t: pol.velocity(prefix, x, t), batch.x_t, batch.x_next, batch.t, N, nu
                )
                lr_ = logp - batch.logp
            d = action_drift(a1, a0)
            print(
                f"{name:30s} {adv_name:9s} {d:17.2e} {d**0.5:6.3f} {action_drift(mu1, mu0):16.2e} "
                f"{float((lr_.exp() - 1).abs().gt(cfg.rl.clip_eps).float().mean()):9.3f} {float(lr_.abs().mean()):11.3f}"
            )
    print(
        "\nEuler-chunk drift: mean squared change of pi(o, p; x_1) with fixed x_1 (normalised action units); "
        "ratio-mean shift: the same for the stochastic step's Gaussian mean (Eq. A2)."
    )


if __name__ == "__main__":
    main()
