"""Faults a long run must survive: corrupted or truncated checkpoints (refused by name; resume falls
back to the previous kept iteration) and SIGTERM / SIGINT during training (the iteration in progress
is dropped, the checkpoint kept, the exit code says so, --resume continues)."""

import json
import math
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace

import pytest

from mosar.io import exclusive_dir, read_metrics
from mosar.method.config import SMOKE_TRAIN
from mosar.method.checkpointing import SignalGuard, TrainingInterrupted
from mosar.method.trainer import Trainer
from mosar.pretrain import PretrainConfig, pretrain
from mosar.policy.checkpoint import CorruptCheckpoint, load_policy, verify_checkpoint


def _flip_byte(path, offset=-100):
    data = bytearray(path.read_bytes())
    data[offset] ^= 0xFF
    path.write_bytes(bytes(data))


def test_a_corrupted_or_truncated_checkpoint_is_refused_by_name(tiny_base, tmp_path):
    import shutil

    good = tmp_path / "good"
    shutil.copytree(tiny_base, good)
    verify_checkpoint(good)
    load_policy(good)
    bad = tmp_path / "flipped"
    shutil.copytree(tiny_base, bad)
    _flip_byte(bad / "model.safetensors")
    with pytest.raises(CorruptCheckpoint, match="model.safetensors is corrupted"):
        load_policy(bad)
    short = tmp_path / "truncated"
    shutil.copytree(tiny_base, short)
    (short / "config.json").write_text((short / "config.json").read_text()[:20])
    with pytest.raises(CorruptCheckpoint, match="config.json is corrupted or truncated"):
        load_policy(short)
    from mosar.cli import main

    assert main(["eval", "--checkpoint", str(bad), "--out", str(tmp_path / "e")]) == 2  # one clear line, no traceback
    legacy = tmp_path / "legacy"  # written before checksums existed: still loads
    shutil.copytree(tiny_base, legacy)
    (legacy / "checksums.json").unlink()
    load_policy(legacy)


def test_resume_skips_a_corrupted_latest_iteration_for_the_one_before(tiny_base, tmp_path, capsys):
    cfg = SMOKE_TRAIN.override(checkpoint=tiny_base, out=str(tmp_path / "run"), threads=1, iterations=2)
    tr = Trainer(cfg, progress=False)
    try:
        tr.run()
    finally:
        tr.close()
    _flip_byte(tmp_path / "run" / "iter_0002" / "trainer_state.pt")
    tr = Trainer(replace(cfg, iterations=3, resume=True), progress=False)
    try:
        history = tr.run()
    finally:
        tr.close()
    err = capsys.readouterr().err
    assert (
        "cannot resume from iter_0002" in err
        and "trainer_state.pt is corrupted" in err
        and "resuming from iter_0001" in err
    )
    assert [m["iteration"] for m in history] == [1, 2]
    lines = (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(line)["iteration"] for line in lines] == [0, 1, 2]

    def no_bare_nan(token):
        raise ValueError(f"metrics.jsonl holds a bare {token}: not JSON")

    tr.log({"iteration": 3, "task/r_T_raw": float("nan")})  # a rate with no episodes
    lines = (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()
    assert json.loads(lines[-1], parse_constant=no_bare_nan)["task/r_T_raw"] is None  # strict parsers (jq, JS) read it
    assert math.isnan(read_metrics(tmp_path / "run" / "metrics.jsonl")[-1]["task/r_T_raw"])
    for d in ("iter_0002", "iter_0003"):
        _flip_byte(tmp_path / "run" / d / "model.safetensors")
    with pytest.raises(ValueError, match="no kept iteration is intact"):
        Trainer(replace(cfg, iterations=4, resume=True), progress=False).load()


def test_resume_repairs_a_torn_log_line_an_unverified_truncated_checkpoint_and_a_garbage_pointer(
    tiny_base, tmp_path, capsys
):
    """A kill while writing metrics.jsonl leaves a torn last line; a checkpoint without checksums.json
    whose weights are truncated is refused by name (not a SafetensorError traceback); a garbage
    ``latest`` names no file: resume drops the line, falls back to the previous kept iteration and
    finishes."""
    from mosar.policy.checkpoint import resolve_checkpoint

    run = tmp_path / "run"
    cfg = SMOKE_TRAIN.override(checkpoint=tiny_base, out=str(run), threads=1, iterations=2)
    tr = Trainer(cfg, progress=False)
    try:
        tr.run()
    finally:
        tr.close()
    with open(run / "metrics.jsonl", "a") as f:
        f.write('{"iteration": 5, "succ')
    (run / "iter_0002" / "checksums.json").unlink()
    weights = run / "iter_0002" / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])
    (run / "latest").write_bytes(b"\xff\xfe\x00garbage")
    assert resolve_checkpoint(run) == run / "iter_0002"  # newest kept iteration, with a message
    with pytest.raises(CorruptCheckpoint, match="model.safetensors cannot be read"):
        load_policy(run)
    from mosar.cli import main

    assert main(["serve", "--checkpoint", str(run), "--port", "0"]) == 2  # one line, no traceback
    tr = Trainer(replace(cfg, iterations=3, resume=True), progress=False)
    try:
        history = tr.run()
    finally:
        tr.close()
    out = capsys.readouterr()
    assert "dropped a torn last line" in out.out
    assert (
        "cannot resume from iter_0002" in out.err
        and "cannot be read" in out.err
        and "resuming from iter_0001" in out.err
    )
    assert [m["iteration"] for m in history] == [1, 2]
    assert [json.loads(line)["iteration"] for line in (run / "metrics.jsonl").read_text().splitlines()] == [0, 1, 2]


def test_a_torn_last_log_line_of_a_checkpointed_iteration_is_restored_from_its_checkpoint(tiny_base, tmp_path, capsys):
    """The log line is written after the checkpoint: a torn last line is a finished iteration's record, which
    resume puts back from the checkpoint instead of deleting it (issue 45, case 7)."""
    run = tmp_path / "run"
    cfg = SMOKE_TRAIN.override(checkpoint=tiny_base, out=str(run), threads=1, iterations=3)
    tr = Trainer(cfg, progress=False)
    try:
        tr.run()
    finally:
        tr.close()
    lines = (run / "metrics.jsonl").read_text().splitlines()
    (run / "metrics.jsonl").write_text("".join(line + "\n" for line in lines[:-1]) + lines[-1][: len(lines[-1]) // 2])
    tr = Trainer(replace(cfg, iterations=4, resume=True), progress=False)
    try:
        tr.run()
    finally:
        tr.close()
    out = capsys.readouterr().out
    assert "dropped a torn last line" in out and "restored iteration 2's record from its checkpoint" in out
    records = read_metrics(run / "metrics.jsonl")
    assert [r["iteration"] for r in records] == [0, 1, 2, 3]
    assert records[2] == json.loads(lines[2]), "the restored record is the one the run wrote"


def test_resume_refuses_weights_that_do_not_match_the_policy(tiny_base, tmp_path):
    """A renamed tensor in a run without checksums.json is refused by name, not skipped (issue 45, case 8)."""
    from safetensors.torch import load_file, save_file

    run = tmp_path / "run"
    cfg = SMOKE_TRAIN.override(checkpoint=tiny_base, out=str(run), threads=1, iterations=1)
    tr = Trainer(cfg, progress=False)
    try:
        tr.run()
    finally:
        tr.close()
    for d in run.glob("iter_*"):
        (d / "checksums.json").unlink()
        weights = load_file(d / "model.safetensors")
        key = sorted(weights)[0]
        weights[key + "_renamed"] = weights.pop(key)
        save_file(weights, d / "model.safetensors")
    with pytest.raises(ValueError, match="does not match its config: missing .*unexpected"):
        Trainer(replace(cfg, iterations=2, resume=True), progress=False).load()


def test_a_signal_outside_a_critical_section_interrupts_and_inside_one_waits():
    guard = SignalGuard()
    with guard:
        with pytest.raises(TrainingInterrupted) as err:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(1)
        assert err.value.exit_code == 143
        reached_end = False
        with pytest.raises(TrainingInterrupted):
            with guard.critical():
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(0.2)
                reached_end = True
        assert reached_end
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # handlers restored


@pytest.mark.slow
def test_sigterm_during_training_keeps_the_checkpoint_and_resume_finishes(tiny_base, tmp_path):
    out = tmp_path / "run"
    cmd = [
        sys.executable,
        "-m",
        "mosar.cli",
        "train",
        "smoke",
        "--checkpoint",
        tiny_base,
        "--out",
        str(out),
        "--iterations",
        "4",
        "--threads",
        "1",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 300
    while not (out / "latest").exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.2)
    assert proc.poll() is None, proc.communicate()
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err
    assert "interrupted by SIGTERM" in err and "--resume" in err
    kept = (out / "latest").read_text().strip()
    assert (out / kept / "checksums.json").exists()
    done = subprocess.run(cmd + ["--resume"], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    lines = (out / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(line)["iteration"] for line in lines] == [0, 1, 2, 3]


def test_a_run_directory_takes_one_writer_at_a_time(tiny_base, tmp_path):
    """A second trainer (or pretraining) on a run that another process still writes (a resume started before the first had
    died) is refused at once with the holder's pid, instead of both appending to one log; a lock file left by
    a process that has exited does not block."""
    run = tmp_path / "run"
    run.mkdir()
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time\nfrom mosar.io import exclusive_dir\n"
            "with exclusive_dir(sys.argv[1]):\n    print('held', flush=True); time.sleep(60)",
            str(run),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        cfg = SMOKE_TRAIN.override(checkpoint=tiny_base, out=str(run), threads=1, iterations=1)
        tr = Trainer(cfg, progress=False)
        try:
            with pytest.raises(ValueError, match=f"in use by another training run \\(pid {holder.pid}\\)"):
                tr.run()
            assert not (run / "metrics.jsonl").exists()  # refused before it wrote anything
        finally:
            tr.close()
        with pytest.raises(ValueError, match=f"in use by another pretraining run \\(pid {holder.pid}\\)"):
            pretrain(
                PretrainConfig().override(out=str(run), tasks=("MustardInRightBin",), episodes_per_task=1),
                progress=False,
            )
        assert not (run / "demos.npz").exists()
    finally:
        holder.kill()
        holder.wait()
    assert (run / ".lock").read_text().strip() == str(holder.pid)  # stale: its holder is gone
    tr = Trainer(cfg, progress=False)
    try:
        assert [m["iteration"] for m in tr.run()] == [0]
    finally:
        tr.close()
    with exclusive_dir(run):  # released at the end of run(): the directory is free again
        pass


def test_a_full_disk_during_training_ends_in_one_line_and_the_checkpoint_stands(
    tiny_base, tmp_path, monkeypatch, capsys
):
    """ENOSPC while checkpointing iteration 2 (34 lines of traceback before): one line, exit 5, iteration 1 intact."""
    import errno

    from mosar.cli import main

    real_save = Trainer.save

    def save(self, metrics=None):
        if self.iteration >= 2:
            raise OSError(errno.ENOSPC, "No space left on device", str(self.out / "iter_0002"))
        return real_save(self, metrics)

    monkeypatch.setattr(Trainer, "save", save)
    out = tmp_path / "run"
    code = main(
        [
            "train",
            "smoke",
            "--checkpoint",
            tiny_base,
            "--out",
            str(out),
            "--iterations",
            "3",
            "--threads",
            "1",
        ]
    )
    err = capsys.readouterr().err
    assert code == 5 and "No space left on device" in err and "iter_0001) is intact" in err and "Traceback" not in err
    load_policy(out)  # the last checkpoint loads
    # a full disk at start-up (the run directory, config.json) is one line too, before any rollout
    real_init = Trainer.__init__

    def init(self, cfg, *a, **k):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "run2" / "config.json"))

    monkeypatch.setattr(Trainer, "__init__", init)
    code = main(["train", "smoke", "--checkpoint", tiny_base, "--out", str(tmp_path / "run2")])
    err = capsys.readouterr().err
    assert code == 5 and "could not start: No space left on device" in err and "Traceback" not in err
    monkeypatch.setattr(Trainer, "__init__", real_init)
