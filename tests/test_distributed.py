"""Data-parallel learners: 2 gloo ranks on this machine, 2 smoke iterations. Each rank owns half the
envs; after every optimizer step the parameters are bit-identical on both ranks; the logged metrics
aggregate both ranks' envs; rank 0 writes the checkpoint (with rank 1's sampler state) and --resume
continues on 2 ranks."""

import hashlib
import json
import os
import pickle
import socket
from dataclasses import replace

import pytest
import torch
import torch.multiprocessing as mp

from mosar.method.config import SMOKE_TRAIN
from mosar.method.schedule import owned_envs


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rank_main(rank, world, port, cfg, out_file):
    import torch.distributed as dist

    import mosar.method.trainer as trainer_mod

    os.environ.update(
        MASTER_ADDR="127.0.0.1",
        MASTER_PORT=str(port),
        RANK=str(rank),
        WORLD_SIZE=str(world),
        MOSAR_DIST_BACKEND="gloo",
        OMP_NUM_THREADS="1",
    )
    tr = trainer_mod.Trainer(cfg, progress=False)
    hashes, local_samples = [], []
    step = trainer_mod.clipped_step

    def recorded_step(opt, max_norm):
        norm = step(opt, max_norm)
        flat = torch.cat([p.detach().reshape(-1) for p in tr.policy.parameters()])
        hashes.append(hashlib.sha256(flat.numpy().tobytes()).hexdigest())
        return norm

    build = tr.build_batch

    def recorded_build(raw, plans):
        b = build(raw, plans)
        local_samples.append(len(b))
        return b

    trainer_mod.clipped_step = recorded_step
    tr.build_batch = recorded_build
    try:
        history = tr.run()
    finally:
        tr.close()
    with open(out_file, "wb") as f:
        pickle.dump({"hashes": hashes, "samples": local_samples, "history": history, "own": tr.own}, f)
    dist.destroy_process_group()


def _run(world, cfg, tmp_path, tag):
    files = [str(tmp_path / f"{tag}_rank{r}.pkl") for r in range(world)]
    port = _free_port()
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_rank_main, args=(r, world, port, cfg, files[r])) for r in range(world)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(timeout=600)
    assert all(p.exitcode == 0 for p in procs), [p.exitcode for p in procs]
    out = []
    for f in files:
        with open(f, "rb") as fh:
            out.append(pickle.load(fh))
    return out


@pytest.mark.slow
@pytest.mark.parametrize("method", ["mosar", "grpo"])
def test_two_gloo_ranks_keep_identical_parameters_and_aggregate_metrics(tiny_base, tmp_path, method):
    cfg = SMOKE_TRAIN.override(checkpoint=tiny_base, out=str(tmp_path / "run"), threads=1, method=method, iterations=2)
    r0, r1 = _run(2, cfg, tmp_path, "a")
    assert sorted(r0["own"] + r1["own"]) == list(range(len(cfg.tasks) * cfg.rollout.envs_per_task))
    assert not set(r0["own"]) & set(r1["own"])
    assert len(r0["hashes"]) >= 2 * cfg.rl.epochs and r0["hashes"] == r1["hashes"]  # after every optimizer step
    for m0, m1, n0, n1 in zip(r0["history"], r1["history"], r0["samples"], r1["samples"]):
        assert m0["samples"] == n0 + n1  # both ranks' envs
        same = {k for k in m0 if not k.startswith(("time/", "drift/"))}
        assert {k: repr(m0[k]) for k in same} == {k: repr(m1[k]) for k in same}  # repr: nan equals nan
    lines = (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(line)["iteration"] for line in lines] == [0, 1]
    latest = (tmp_path / "run" / "latest").read_text().strip()
    assert (tmp_path / "run" / latest / "rank1_state.pt").exists()
    if method == "mosar":
        resumed = _run(2, replace(cfg, iterations=3, resume=True), tmp_path, "b")
        assert [m["iteration"] for m in resumed[0]["history"]] == [2]
        assert resumed[0]["hashes"] == resumed[1]["hashes"]
        lines = (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()
        assert [json.loads(line)["iteration"] for line in lines] == [0, 1, 2]


def test_envs_that_do_not_split_over_the_ranks_are_refused(tiny_base, tmp_path, monkeypatch):

    with pytest.raises(ValueError, match="does not split over 4 ranks"):
        owned_envs(8, envs_per_task=4, unit=2, rank=0, world=4)  # GRPO groups of 2 over 4 ranks
