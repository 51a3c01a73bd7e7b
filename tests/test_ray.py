"""RayEnvs on a private local Ray: the same seeds give the same layouts, observations and training
metrics as SubprocEnvs."""

from dataclasses import replace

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
    specs = [EnvSpec("MustardInRightBin", i) for i in range(3)] + [EnvSpec("BowlStackingLeftOnRight", i) for i in range(3)]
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
    base = str(save_policy(tmp_path / "base", BuiltinVLA(BuiltinVLAConfig(image_size=32, width=64, prefix_layers=1,
                                                                          expert_layers=1, chunk_horizon=4))))
    runs = []
    for backend in ("subproc", "ray"):
        tr = Trainer(replace(SMOKE_TRAIN, checkpoint=base, out=str(tmp_path / backend), threads=1, workers=2,
                             env_backend=backend), progress=False)
        try:
            runs.append([{k: v for k, v in m.items() if not k.startswith("time/")} for m in tr.run()])
        finally:
            tr.close()
    assert repr(runs[0]) == repr(runs[1])
    with pytest.raises(ValueError, match="unknown env_backend 'slurm'"):
        replace(SMOKE_TRAIN, env_backend="slurm")
