"""RayEnvs on a private local Ray: the same seeds give the same layouts, observations and training
metrics as SubprocEnvs."""

import numpy as np
import pytest
import torch

ray = pytest.importorskip("ray")  # the [ray] extra, which scripts/setup.sh installs

from mosar.envs.ray_envs import RayEnvs, connect  # noqa: E402
from mosar.envs.tabletop import EnvConfig  # noqa: E402
from mosar.envs.vector import EnvSpec, SubprocEnvs  # noqa: E402
from mosar.method.config import SMOKE_TRAIN  # noqa: E402
from mosar.method.trainer import Trainer  # noqa: E402
from mosar.policy.builtin import BuiltinVLA, BuiltinVLAConfig  # noqa: E402
from mosar.policy.checkpoint import save_policy  # noqa: E402


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    connect("local", num_cpus=2)
    yield
    ray.shutdown()


def _roll(envs):
    rng = np.random.default_rng(0)
    out = [envs.reset()["external"]]
    for _ in range(3):
        step = envs.step_chunk(rng.uniform(-1, 1, (envs.num_envs, 2, 5)))
        out += [step.obs["external"], step.obs["state"], step.outcome]
    envs.reconfigure(envs.specs[::-1])
    out.append(envs.reset()["state"])
    return out


def test_ray_envs_match_subproc_envs():
    specs = [EnvSpec("MustardInRightBin", i) for i in range(3)] + [
        EnvSpec("BowlStackingLeftOnRight", i) for i in range(3)
    ]
    got = []
    for backend in (SubprocEnvs, RayEnvs):
        envs = backend(specs, EnvConfig(image_size=16), seed=3, num_workers=2)
        try:
            got.append(_roll(envs))
        finally:
            envs.close()
    for a, b in zip(*got):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_training_on_ray_gives_the_subproc_metrics(tmp_path):
    torch.manual_seed(0)
    base = str(
        save_policy(
            tmp_path / "base",
            BuiltinVLA(BuiltinVLAConfig(image_size=32, width=64, prefix_layers=1, expert_layers=1, chunk_horizon=4)),
        )
    )
    runs = []
    for backend in ("subproc", "ray"):
        tr = Trainer(
            SMOKE_TRAIN.override(
                checkpoint=base, out=str(tmp_path / backend), threads=1, workers=2, env_backend=backend
            ),
            progress=False,
        )
        try:
            runs.append([{k: v for k, v in m.items() if not k.startswith("time/")} for m in tr.run()])
        finally:
            tr.close()
    assert repr(runs[0]) == repr(runs[1])
    with pytest.raises(ValueError, match="unknown env_backend 'slurm'"):
        SMOKE_TRAIN.override(env_backend="slurm")


def test_a_killed_actor_is_replaced_and_replayed():
    """Kill an env actor between two chunks of an episode: the run goes on with the observations an
    uninterrupted run has."""
    specs = [EnvSpec("MustardInRightBin", i) for i in range(2)] + [EnvSpec("SauceBottlesCrate", i) for i in range(2)]
    cfg = EnvConfig(image_size=32)
    rng = np.random.default_rng(1)
    acts = [rng.uniform(-1, 1, (4, 3, 5)) for _ in range(4)]

    def roll(kill_at=None):
        envs = RayEnvs(specs, cfg, seed=3, num_workers=2)
        try:
            envs.reset()
            envs.reset()  # the second episode: a replacement must start it, not the first
            out = []
            for c, a in enumerate(acts):
                if c == kill_at:
                    ray.kill(envs._actors[0])
                step = envs.step_chunk(a)
                out.append((step.obs["external"].copy(), step.obs["state"].copy()))
            return out, envs.restarts
        finally:
            envs.close()

    clean, r0 = roll()
    hurt, r1 = roll(kill_at=2)
    assert (r0, r1) == (0, 1)
    for (a_img, a_st), (b_img, b_st) in zip(clean, hurt):
        assert np.array_equal(a_img, b_img) and np.allclose(a_st, b_st)
