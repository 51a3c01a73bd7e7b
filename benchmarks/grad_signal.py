"""Which RL setting carries signal? The split-half gradient cosine on real rollout batches, against its null.

One pool of real episodes of the base (the trainer's own rollout: hybrid sampler, ``--waves`` waves of
``--envs`` envs, k = ``--rollouts-per-state`` rollouts of each initial state, one of the task's training
prompts per wave as App. A.5), then for each setting every episode's advantage-weighted score gradient
``u_e = grad sum_t A_{e,t} log p_{e,t}`` (count-sketched, ``mosar.rl.signal``), and for batches of
``--episodes`` episodes the cosine between the gradients of two random halves of the groups
(``--draws`` draws), beside the same with the advantages' link to the episodes broken (group advantages
shuffled within their groups; critic advantages given random signs). The grid:

- ``adv``: ``group`` (GRPO: success, or with ``--grasp-bonus`` b the score success + b for a failure that held a
  picked object (``mosar.rl.rewards``), standardised within the k rollouts of a state) or ``critic`` (GAE(0.99,
  0.95) on a value head fitted to the episodes' discounted successes, cross-fitted on the other half of the
  groups, normalised over the pool; its explained variance is printed);
- ``k``: rollouts per state (group advantages on the first k of each group of the pool);
- ``logp``: the chunk's log-prob over all H steps (Eq. A3) or the ``executed`` steps only;
- ``params``: which parameters the gradient is over (``expert``; ``expert+lora``).

The stochastic window J and the noise level change the rollouts: ``--window`` makes a pool with another J,
``--noisy-chunks m`` one whose episodes take the stochastic step in m chunks only (the rest deterministic),
``--shared-noise`` one whose groups share x_1 at every chunk (their outcomes part by the stochastic steps alone).
Prints a table and writes ``OUT/signal.json`` and ``OUT/signal.md``; the pool is kept in ``OUT/pool.pt``
(a second run with other settings reuses it).

    python benchmarks/grad_signal.py --task LargerObjectRaisinBoxInBin --waves 8 --envs 128 --out runs/grad_signal
"""

from __future__ import annotations

import argparse
import copy
from collections import Counter
import os
import time
from pathlib import Path

import numpy as np
import torch
from rich.progress import Progress

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from mosar.flow.sampling import transition_logprob  # noqa: E402
from mosar.rl.critic import fit_value_head  # noqa: E402
from mosar.rl.fpo import flow_draws, flow_matching_losses  # noqa: E402
from mosar.io import write_json_atomic, write_text_atomic  # noqa: E402
from mosar.method.config import CPU_TRAIN  # noqa: E402
from mosar.diagnostics.options import add_choice_arg, add_exploration_args, exploration_fields  # noqa: E402
from mosar.method.trainer import Trainer  # noqa: E402
from mosar.policy.checkpoint import packaged_base  # noqa: E402
from mosar.rl.rewards import episode_scores  # noqa: E402
from mosar.rl.advantages import gae, grpo_advantages, normalize_advantages, shuffle_within_groups  # noqa: E402
from mosar.rl.signal import (
    CountSketch,
    episodes_for_cosine,
    group_outcome_spread,
    permutation_signal,
    snr_from_rho,  # noqa: E402
    split_half_cosines,
    split_half_snr,
)


def collect_pool(trainer: Trainer, waves: int, progress: Progress) -> dict:
    """``waves`` rollouts of the (unchanged) base, each at its own layouts and training prompt."""
    keep = ("vision", "state", "x_t", "x_next", "t", "actions", "env", "chunk")
    parts: dict[str, list] = {k: [] for k in (*keep, "prompt", "episode")}
    ep_success, ep_group, ep_chunks, ep_term, ep_outcome = [], [], [], [], []
    n = trainer.num_envs
    bar = progress.add_task("rollout waves", total=waves)
    for w in range(waves):
        trainer.iteration = w
        plans, _ = trainer.plan()
        raw = trainer.rollout(plans)
        noisy = raw.noisy  # --noisy-chunks: only the chunks that took a stochastic step carry a transition
        for k in keep:
            parts[k].append(getattr(raw, k)[noisy])
        parts["prompt"] += [plans[e].prompt for e in raw.env[noisy].tolist()]
        parts["episode"].append(raw.env[noisy] + w * n)
        ep_success.append(raw.success.astype(np.float32))
        ep_group.append(w * (n // trainer.group_size) + np.arange(n) // trainer.group_size)
        ep_chunks.append(raw.valid.sum(0))
        ep_term.append(raw.term.any(0))
        ep_outcome += list(raw.outcome)
        progress.advance(bar)
    pool = {k: torch.cat(v) for k, v in parts.items() if k != "prompt"}
    pool.update(
        prompt=parts["prompt"],
        success=np.concatenate(ep_success),
        group=np.concatenate(ep_group),
        chunks=np.concatenate(ep_chunks),
        terminated=np.concatenate(ep_term),
        group_size=trainer.group_size,
        outcome=ep_outcome,
    )
    return pool


def discounted_returns(pool: dict, gamma: float) -> torch.Tensor:
    """Per sample the episode's discounted success, gamma^(chunks left - 1) * success (reward at the last chunk)."""
    last = torch.from_numpy(pool["chunks"])[pool["episode"]] - 1
    succ = torch.from_numpy(pool["success"])[pool["episode"]]
    return succ * gamma ** (last - pool["chunk"]).float()


@torch.no_grad()
def pooled_features(policy, pool: dict, batch: int = 512) -> torch.Tensor:
    out = []
    for i in range(0, len(pool["episode"]), batch):
        sl = slice(i, i + batch)
        out.append(policy.encode_prefix(pool["vision"][sl], pool["state"][sl], pool["prompt"][sl]).pooled.float())
    return torch.cat(out)


def fit_critic(policy, feats: torch.Tensor, returns: torch.Tensor, train: torch.Tensor, steps: int, seed: int):
    """A copy of the policy's value head fitted (Adam 1e-3, MSE, mosar.rl.critic) on the ``train`` samples."""
    torch.manual_seed(seed)
    head = copy.deepcopy(policy.value_head).requires_grad_(True)
    fit_value_head(
        lambda f: head(f).squeeze(-1),
        list(head.parameters()),
        feats[train],
        returns[train],
        steps,
        1e-3,
        torch.Generator().manual_seed(seed),
    )
    return head


def critic_advantages(
    policy, pool: dict, gamma: float, lam: float, steps: int, seed: int
) -> tuple[torch.Tensor, float]:
    """GAE advantages per sample from a value head cross-fitted on the other half of the groups, normalised
    over the pool; and the critic's explained variance of the discounted returns (held-out halves)."""
    feats = pooled_features(policy, pool)
    ret = discounted_returns(pool, gamma)
    fold = torch.from_numpy(pool["group"] % 2 == 1)[pool["episode"]]
    values = torch.zeros_like(ret)
    for f in (False, True):
        head = fit_critic(policy, feats, ret, fold != f, steps, seed)
        with torch.no_grad():
            values[fold == f] = head(feats[fold == f]).squeeze(-1)
    ev = 1.0 - float((ret - values).var() / ret.var())
    adv = torch.zeros_like(ret)
    for e in torch.unique(pool["episode"]).tolist():  # one (T, 1) GAE per episode
        rows = torch.nonzero(pool["episode"] == e).squeeze(1)
        rows = rows[torch.argsort(pool["chunk"][rows])]
        v = values[rows][:, None]
        r = torch.zeros_like(v)
        term = torch.zeros_like(v, dtype=torch.bool)
        if pool["terminated"][e]:
            r[-1], term[-1] = float(pool["success"][e]), True
        nv = torch.cat([v[1:], torch.zeros(1, 1)])  # the time limit ends the task: nothing after it
        trunc = ~term
        trunc[:-1] = False
        a, _ = gae(r, v, nv, term, trunc, gamma, lam)
        adv[rows] = a[:, 0]
    return normalize_advantages(adv), ev


def episode_gradients(
    policy,
    pool: dict,
    weights: torch.Tensor | None,
    params: list,
    sketch: CountSketch,
    scope: str,
    cfg,
    with_lora: bool,
    progress: Progress,
    label: str,
) -> torch.Tensor:
    """Per episode the sketch of ``grad sum_t w_t log p_t`` (``weights`` None: w = 1, the score sum); an episode
    without a stochastic transition (``--noisy-chunks``, all of them after its end) has a zero gradient.
    ``scope``: log p over ``all`` H chunk steps or the ``executed`` ones; ``flow``: FPO's log-likelihood surrogate in
    its place, minus the flow-matching loss of the executed chunk steps at ``cfg.flow_draws`` draws fixed per episode
    (mosar.rl.fpo)."""
    steps = None if scope == "all" else pool["k_exec"]
    n_ep = len(pool["success"])
    out = torch.zeros(n_ep, sketch.buckets)
    bar = progress.add_task(label, total=n_ep)
    for e in range(n_ep):
        rows = torch.nonzero(pool["episode"] == e).squeeze(1)
        if len(rows) == 0:
            progress.advance(bar)
            continue
        prompts = [pool["prompt"][i] for i in rows.tolist()]
        with torch.set_grad_enabled(with_lora):
            prefix = policy.encode_prefix(pool["vision"][rows], pool["state"][rows], prompts)
        if scope == "flow":
            m = cfg.rl.flow_draws
            eps, t = flow_draws(len(rows), m, *pool["actions"].shape[1:], torch.Generator().manual_seed(e))
            logp = -flow_matching_losses(
                lambda x, t: policy.velocity(prefix, x, t), pool["actions"][rows], eps, t, steps
            )
        else:
            logp = transition_logprob(
                lambda x, t: policy.velocity(prefix, x, t),
                pool["x_t"][rows],
                pool["x_next"][rows],
                pool["t"][rows],
                cfg.rollout.num_denoise_steps,
                cfg.rollout.noise_level,
                steps,
            )
        w = torch.ones(len(rows)) if weights is None else weights[rows]
        grads = torch.autograd.grad((w * logp).sum(), params, allow_unused=True)
        flat = torch.cat([(g if g is not None else torch.zeros_like(p)).flatten() for g, p in zip(grads, params)])
        out[e] = sketch(flat)
        progress.advance(bar)
    return out


def cached(path: Path, make) -> torch.Tensor:
    """The per-episode gradient sketches kept beside the pool: a second run (other batch sizes, draws, nulls)
    re-reads them instead of recomputing 1,000 backward passes."""
    if path.exists():
        return torch.load(path)
    value = make()
    torch.save(value, path.with_suffix(".tmp"))
    os.replace(path.with_suffix(".tmp"), path)
    return value


def summarise(cos: np.ndarray, null: np.ndarray, episodes: int) -> dict:
    snr = split_half_snr(float(cos.mean()), episodes / 2)
    return {
        "episodes": episodes,
        "cos": float(cos.mean()),
        "cos_sd": float(cos.std(ddof=1)),
        "null": float(null.mean()),
        "null_sd": float(null.std(ddof=1)),
        "snr_per_episode": snr,
        "episodes_for_cos_0.5": episodes_for_cosine(snr),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="LargerObjectRaisinBoxInBin")
    ap.add_argument("--checkpoint", default=None, help="base (default: the packaged one)")
    ap.add_argument("--waves", type=int, default=8)
    ap.add_argument("--envs", type=int, default=128, help="envs per wave")
    ap.add_argument("--rollouts-per-state", type=int, default=8)
    ap.add_argument(
        "--window", type=int, default=CPU_TRAIN.rollout.stochastic_window, help="stochastic window J of the rollouts"
    )
    ap.add_argument("--episodes", type=int, nargs="+", default=[128, 256, 512, 1024], help="batch sizes to score")
    ap.add_argument("--ks", type=int, nargs="+", default=[2, 4, 8], help="rollouts per state for group advantages")
    ap.add_argument("--params", nargs="+", default=["expert", "expert+lora"], choices=["expert", "expert+lora"])
    ap.add_argument(
        "--logp",
        nargs="+",
        default=["all", "executed"],
        choices=["all", "executed", "flow"],
        help="the chain's log-prob over all H or the executed steps, or FPO's flow-matching surrogate (executed steps)",
    )
    add_choice_arg(
        ap, "rollout_sampler", "the pool's sampler (euler: x_1 its only randomness; only --logp flow sees it)"
    )
    ap.add_argument("--advs", nargs="+", default=["group", "critic"], choices=["group", "critic"])
    ap.add_argument(
        "--grasp-bonus",
        type=float,
        nargs="+",
        default=[0.0],
        help="group advantages on success + this bonus for a failure that held a picked object (0: success)",
    )
    add_exploration_args(ap)
    ap.add_argument("--draws", type=int, default=40)
    ap.add_argument("--perms", type=int, default=200, help="permutations of the whole-batch test (pairwise_signal)")
    ap.add_argument("--buckets", type=int, default=2**16)
    ap.add_argument("--critic-steps", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="runs/grad_signal")
    a = ap.parse_args()
    if a.noisy_chunks and "critic" in a.advs:
        ap.error(
            "--noisy-chunks keeps only the noisy chunks' transitions: the critic's GAE needs every chunk (--advs group)"
        )
    if a.rollout_sampler == "euler" and set(a.logp) - {"flow"}:
        ap.error("an Euler pool takes no stochastic denoising step: only --logp flow has a density to score")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = CPU_TRAIN.override(
        method="grpo",
        tasks=(a.task,),
        envs_per_task=a.envs,
        grpo_group_size=a.rollouts_per_state,
        stochastic_window=a.window,
        **exploration_fields(a),
        rl_objective="flow" if a.rollout_sampler == "euler" else "chain",
        rollout_sampler=a.rollout_sampler,
        checkpoint=a.checkpoint or str(packaged_base()),
        out=str(out / "trainer"),
        seed=a.seed,
        tensorboard=False,
        probe_per_cell=0,
    )
    trainer = Trainer(cfg, progress=False)
    policy = trainer.policy
    rng = np.random.default_rng(a.seed)
    t0 = time.perf_counter()
    with Progress() as progress:
        quiet = (f"_m{a.noisy_chunks}" if a.noisy_chunks else "") + ("_crn" if a.shared_noise else "")
        quiet += f"_nu{a.noise_level:g}" if a.noise_level != CPU_TRAIN.rollout.noise_level else ""
        quiet += "_euler" if a.rollout_sampler == "euler" else ""
        pool_path = out / f"pool_J{a.window}{quiet}_k{a.rollouts_per_state}_w{a.waves}x{a.envs}.pt"
        if pool_path.exists():
            pool = torch.load(pool_path, weights_only=False)
        else:
            pool = collect_pool(trainer, a.waves, progress)
            torch.save(pool, pool_path)
        if "flow" in a.logp and "actions" not in pool:
            raise SystemExit(f"{pool_path} keeps no chunks (made before --logp flow): remove it to roll a new pool")
        pool["k_exec"] = trainer.k_exec
        trainer.close()
        t_pool = time.perf_counter() - t0
        n_ep = len(pool["success"])
        print(
            f"pool: {n_ep} episodes, {len(pool['episode'])} transitions, success {pool['success'].mean():.3f}, "
            f"{t_pool:.0f} s"
        )
        outcomes = dict(Counter(pool.get("outcome", [])).most_common())
        print(f"outcomes: {outcomes}")
        spread = {k: group_outcome_spread(pool["success"][np.arange(n_ep) % pool["group_size"] < k], k) for k in a.ks}
        for k, sp in spread.items():
            print(f"groups of {k}: {sp['mixed']:.0%} mixed, {sp['within']:.0%} of the success variance within groups")
        if any(a.grasp_bonus) and "outcome" not in pool:
            raise SystemExit(
                f"{pool_path} has no episode outcomes (made before --grasp-bonus): remove it to roll a new pool"
            )
        k_pool = pool["group_size"]
        groups = pool["group"]
        rows, tests = [], []
        critic = {}
        if "critic" in a.advs:
            adv_c, ev = critic_advantages(policy, pool, cfg.rl.gamma, cfg.rl.gae_lambda, a.critic_steps, a.seed)
            critic = {"adv": adv_c, "explained_variance": ev}
            print(f"critic (cross-fitted value head): explained variance {ev:.3f} of the discounted returns")
        sketch = None
        for pname in a.params:
            names = ["expert"] + (["language_lora"] if pname == "expert+lora" else [])
            params = [p for g in names for p in policy.parameter_groups()[g]]
            for p in params:
                p.requires_grad_(True)
            sketch = CountSketch(sum(p.numel() for p in params), a.buckets, a.seed)
            for scope in a.logp:
                t1 = time.perf_counter()
                score = cached(
                    out / f"{pool_path.stem}_score_{pname}_{scope}_m{a.buckets}.pt",
                    lambda: episode_gradients(
                        policy,
                        pool,
                        None,
                        params,
                        sketch,
                        scope,
                        cfg,
                        pname != "expert",
                        progress,
                        f"score {pname} {scope}",
                    ),
                )
                sec = time.perf_counter() - t1
                for bonus in a.grasp_bonus if "group" in a.advs else []:
                    succ = torch.from_numpy(episode_scores(pool["success"], pool.get("outcome", [""] * n_ep), bonus))
                    for k in a.ks:
                        sel = np.nonzero(np.arange(n_ep) % k_pool < k)[0]  # the first k rollouts of each state
                        adv = grpo_advantages(succ[sel], k)
                        gen = torch.Generator().manual_seed(a.seed)
                        u = adv[:, None] * score[sel]
                        u0 = lambda adv=adv, k=k, sel=sel: shuffle_within_groups(adv, k, gen)[:, None] * score[sel]  # noqa: E731
                        test = permutation_signal(u, u0, groups[sel], a.perms)  # every episode of the selection at once
                        tests.append(
                            {
                                "adv": "group",
                                "k": k,
                                "logp": scope,
                                "params": pname,
                                "grasp_bonus": bonus,
                                "episodes": len(sel),
                                **test,
                                "snr_per_episode": snr_from_rho(test["rho"], k),
                            }
                        )
                        for n in a.episodes:
                            if n > len(sel):
                                continue
                            c = split_half_cosines(u, groups[sel], n // k, a.draws, rng)
                            c0 = split_half_cosines(u0, groups[sel], n // k, a.draws, rng)  # a fresh shuffle per draw
                            rows.append(
                                {
                                    "adv": "group",
                                    "k": k,
                                    "logp": scope,
                                    "params": pname,
                                    "grasp_bonus": bonus,
                                    **summarise(c, c0, n),
                                    "seconds_per_episode": sec / n_ep,
                                }
                            )
                if "critic" in a.advs:
                    t1 = time.perf_counter()
                    u = cached(
                        out / f"{pool_path.stem}_critic_{pname}_{scope}_m{a.buckets}_s{a.critic_steps}.pt",
                        lambda: episode_gradients(
                            policy,
                            pool,
                            critic["adv"],
                            params,
                            sketch,
                            scope,
                            cfg,
                            pname != "expert",
                            progress,
                            f"critic {pname} {scope}",
                        ),
                    )
                    sec = time.perf_counter() - t1
                    signs = lambda u=u: torch.from_numpy(rng.choice([-1.0, 1.0], n_ep).astype(np.float32))[:, None] * u  # noqa: E731
                    test = permutation_signal(u, signs, groups, a.perms)
                    tests.append(
                        {
                            "adv": "critic",
                            "k": k_pool,
                            "logp": scope,
                            "params": pname,
                            "grasp_bonus": 0.0,
                            "episodes": n_ep,
                            **test,
                            "snr_per_episode": snr_from_rho(test["rho"], k_pool),
                        }
                    )
                    for n in a.episodes:
                        if n > n_ep:
                            continue
                        c = split_half_cosines(u, groups, n // k_pool, a.draws, rng)
                        c0 = split_half_cosines(signs, groups, n // k_pool, a.draws, rng)  # fresh random signs per draw
                        rows.append(
                            {
                                "adv": "critic",
                                "k": k_pool,
                                "logp": scope,
                                "params": pname,
                                "grasp_bonus": 0.0,
                                **summarise(c, c0, n),
                                "seconds_per_episode": sec / n_ep,
                            }
                        )
    meta = {
        "task": a.task,
        "checkpoint": cfg.checkpoint,
        "window": a.window,
        "noisy_chunks": a.noisy_chunks,
        "shared_noise": a.shared_noise,
        "noise_level": a.noise_level,
        "rollout_sampler": a.rollout_sampler,
        "waves": a.waves,
        "envs": a.envs,
        "rollouts_per_state": k_pool,
        "pool_episodes": n_ep,
        "pool_success": float(pool["success"].mean()),
        "draws": a.draws,
        "buckets": a.buckets,
        "seed": a.seed,
        "pool_seconds": t_pool,
        "critic_explained_variance": critic.get("explained_variance"),
        "outcomes": outcomes,
        "group_spread": {str(k): v for k, v in spread.items()},
    }
    write_json_atomic(out / f"signal_J{a.window}{quiet}.json", {"meta": meta, "rows": rows, "tests": tests})
    lines = [
        "| adv | grasp bonus | k | log-prob | params | episodes | split-half cos | null | per-episode SNR | episodes for cos 0.5 |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['adv']} | {r['grasp_bonus']:g} | {r['k']} | {r['logp']} | {r['params']} | {r['episodes']} | {r['cos']:+.3f} ± "
            f"{r['cos_sd']:.3f} | {r['null']:+.3f} ± {r['null_sd']:.3f} | {r['snr_per_episode']:.2e} | "
            f"{r['episodes_for_cos_0.5']:.0f} |"
        )
    lines += [
        "",
        "Every episode of the selection at once: pairwise_signal rho (the share of a group gradient's energy the "
        f"other groups share) against {a.perms} permutations",
        "",
        "| adv | grasp bonus | k | log-prob | params | episodes | rho | null | p | per-episode SNR |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in tests:
        lines.append(
            f"| {r['adv']} | {r['grasp_bonus']:g} | {r['k']} | {r['logp']} | {r['params']} | {r['episodes']} | "
            f"{r['rho']:+.4f} | {r['null_mean']:+.4f} ± {r['null_sd']:.4f} | {r['p']:.3f} | {r['snr_per_episode']:.2e} |"
        )
    table = "\n".join(lines)
    write_text_atomic(out / f"signal_J{a.window}{quiet}.md", table + "\n")
    print(table)


if __name__ == "__main__":
    main()
