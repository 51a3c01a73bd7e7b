"""mosar.diagnostics.chunk_drift (benchmarks/chunk_drift.py drives it): per-channel change of a policy's chunk
against the base's, at the base's states (real MuJoCo, the packaged base)."""

import numpy as np

from mosar.diagnostics import chunk_drift as drift
from mosar.envs.scenes import TASKS
from mosar.eval.run import eval_settings
from mosar.policy.checkpoint import load_policy, packaged_base


def test_the_base_against_itself_moves_nothing_and_a_shifted_z_target_shows_in_z_only(monkeypatch):
    base = load_policy(packaged_base()).eval()
    num_steps, env_cfg = eval_settings(str(packaged_base()), base, time_limit=60)  # long enough to grasp
    shifted = object()  # stands for a policy whose every z target is 0.1 normalised units (1.6 cm) higher
    real = drift.policy_actions

    def actions(policy, *args, **kw):
        if policy is shifted:
            return real(base, *args, **kw) + np.array([0.0, 0.0, 0.1, 0.0, 0.0], dtype=np.float32)
        return real(policy, *args, **kw)

    monkeypatch.setattr(drift, "policy_actions", actions)
    monkeypatch.setattr(drift, "executed_steps", lambda policy: 4)
    table = drift.drift_table(
        base, {"self": base, "z": shifted}, ["MustardInRightBin"], 1, 7, num_steps, env_cfg, log=lambda m: None
    )
    assert table["states"] > 5 and 0 < table["held"] < table["states"]
    for name in ("held", "not held", "held, signed", "not held, signed"):
        assert np.allclose(table["self"][name], 0.0, atol=1e-6), name
        assert np.allclose(table["z"][name], [0.0, 0.0, 1.6, 0.0, 0.0], atol=1e-4), name  # cm: z's half range is 16 cm
    assert table["self"]["grip"][2] == 0.0 and table["z"]["grip"][:2] == table["self"]["grip"][:2]


def _recording_prompts(monkeypatch):
    """The packaged base, short-episode settings, and the list of prompts every chunk is computed under."""
    base = load_policy(packaged_base()).eval()
    num_steps, env_cfg = eval_settings(str(packaged_base()), base, time_limit=12)
    seen = []
    real = drift.policy_actions

    def actions(policy, obs, prompts, *args, **kw):
        seen.append(prompts[0])
        return real(policy, obs, prompts, *args, **kw)

    monkeypatch.setattr(drift, "policy_actions", actions)
    return base, num_steps, env_cfg, seen


def test_the_teacher_row_is_the_base_under_the_tasks_specific_instruction(monkeypatch):
    base, num_steps, env_cfg, seen = _recording_prompts(monkeypatch)
    table = drift.drift_table(
        base, {}, ["MustardInRightBin"], 1, 7, num_steps, env_cfg, log=lambda m: None, teacher_row=True
    )
    teacher = TASKS["MustardInRightBin"].instructions["specific"]
    n = table["states"]
    assert seen[n:] == [teacher] * n and teacher not in seen[:n]  # the base acted under a training prompt
    assert table[drift.TEACHER_ROW]["not held"].sum() > 1e-3  # another prompt, another chunk


def test_under_a_fixed_instruction_the_base_is_its_own_reference(monkeypatch):
    base, num_steps, env_cfg, seen = _recording_prompts(monkeypatch)
    table = drift.drift_table(
        base, {"self": base}, ["MustardInRightBin"], 1, 7, num_steps, env_cfg, log=lambda m: None, instruction="vague"
    )
    n = table["states"]
    assert seen[n:] == [TASKS["MustardInRightBin"].instructions["vague"]] * (2 * n)  # the reference and the run
    assert np.allclose(table["self"]["not held"], 0.0, atol=1e-6)  # the reference is the base under the same prompt
