"""train_many resumes an interrupted run from its last checkpoint (baselines.rl.checkpoint).

A tiny PPO run (a few hundred steps) is interrupted by Ctrl-C during a validation; its
checkpoint is at the start of the rollout in progress.  Rerunning the same command resumes
it to the same total number of steps, and resuming the same checkpoint twice gives the
same numbers (the RNG states are part of the checkpoint).  A checkpoint of another
configuration is never unpickled.  The slow test does the same with SAC (the replay
buffer) against an uninterrupted run.
"""

import json
import shutil
from pathlib import Path

import pytest

pytest.importorskip("stable_baselines3")

from baselines.rl import train_many
from baselines.rl.callbacks import DistortionEvalCallback
from baselines.rl.checkpoint import (
    CHECKPOINT_DIR,
    describe_checkpoint,
    load_checkpoint,
)
from baselines.rl.training import TrainingInterrupted

PPO = {"env_id": "fblin_gym/DuffingIdeal-v0", "n_points": 20, "eval_freq": 128,
       "eval_points": 20, "eval_realisations": 1, "final_eval": False, "net_arch": [8, 8],
       "total_timesteps": 384, "n_envs": 2, "n_steps": 32, "batch_size": 32, "n_epochs": 1}
SAC = {"env_id": "fblin_gym/DuffingIdeal-v0", "n_points": 20, "eval_freq": 256,
       "eval_points": 20, "eval_realisations": 1, "final_eval": False, "net_arch": [8, 8],
       "total_timesteps": 768, "learning_starts": 128, "buffer_size": 2000,
       "batch_size": 32}


def _config(folder: Path, fields: dict) -> Path:
    path = folder / "rl_tiny.json"
    path.write_text(json.dumps({"args": fields}))
    return path


def _argv(algo: str, cfg: Path, root: Path, every: int) -> list[str]:
    return ["--algo", algo, "--config", str(cfg), "--seeds", "0", "--out-root", str(root),
            "--no-progress", "--checkpoint-freq", str(every)]


def _interrupt_at(monkeypatch, step: int) -> None:
    """Ctrl-C right after the validation at ``step`` (as a user's, mid-rollout)."""
    validate = DistortionEvalCallback.evaluate_now

    def evaluate_now(self):
        sc = validate(self)
        if sc["step"] >= step:
            raise KeyboardInterrupt
        return sc

    monkeypatch.setattr(DistortionEvalCallback, "evaluate_now", evaluate_now)


def _curve(run: Path) -> list[tuple]:
    cfg = json.loads((run / "config.json").read_text())
    return [(e["step"], e["d_tot"], e["linear_tracking_error_pct"])
            for e in cfg["evaluations"]]


def test_an_interrupted_run_resumes_from_its_checkpoint_to_the_same_total(
        tmp_path, monkeypatch, capsys):
    cfg = _config(tmp_path, PPO)
    root = tmp_path / "runs"
    with monkeypatch.context() as m:
        _interrupt_at(m, 256)
        with pytest.raises(TrainingInterrupted, match="resume it from its checkpoint at "
                                                      "step 192"):
            train_many.main(_argv("ppo", cfg, root, 64))
    run = root / "ppo_duffingideal_s0"
    saved = json.loads((run / "config.json").read_text())
    assert saved["status"] == "interrupted" and saved["timesteps"] == 256
    state = json.loads((run / CHECKPOINT_DIR / "state.json").read_text())
    # the validation at 256 ran during the rollout 192..256: the checkpoint is its start
    assert state["step"] == 192 and state["replay_buffer"] is False
    assert [h["step"] for h in state["callback"]["history"]] == [0, 128, 256]
    assert not (run / CHECKPOINT_DIR / "replay_buffer.pkl").exists()
    twin = tmp_path / "twin"
    shutil.copytree(root, twin)
    capsys.readouterr()
    for r in (root, twin):
        assert train_many.main(_argv("ppo", cfg, r, 64)) == 0
        out = capsys.readouterr().out
        assert "resuming from its checkpoint at step 192" in out
        assert "resuming from the checkpoint at step 192 (3 validation(s) so far)" in out
        assert "[eval] step 0" not in out and "[eval] step 384" in out
    done = json.loads((run / "config.json").read_text())
    assert done["status"] == "done" and done["timesteps"] == 384
    assert [s for s, *_ in _curve(run)] == [0, 128, 256, 384]
    assert _curve(run)[:3] == [(h["step"], h["d_tot"], h["linear_tracking_error_pct"])
                               for h in state["callback"]["history"]]
    assert _curve(run) == _curve(twin / run.name)  # the same checkpoint: the same run
    assert not (run / CHECKPOINT_DIR).exists()  # done: nothing left to resume
    assert (run / "progress.before-192.csv").is_file() and (run / "progress.csv").is_file()
    # a rerun trains nothing
    assert train_many.main(_argv("ppo", cfg, root, 64)) == 0
    assert "nothing to train" in capsys.readouterr().out


def test_a_checkpoint_of_another_configuration_is_never_unpickled(tmp_path):
    from stable_baselines3 import PPO as PPOClass

    run = tmp_path / "run"
    ck = run / CHECKPOINT_DIR
    ck.mkdir(parents=True)
    (ck / "model.zip").write_bytes(b"not a zip: loading it would fail")
    state = {"format": "fblin_gym.rl_checkpoint/1", "config_hash": "a" * 64, "step": 64,
             "replay_buffer": False}
    (ck / "state.json").write_text(json.dumps(state))
    assert describe_checkpoint(run, "a" * 64) == (64, "checkpoint at step 64")
    assert describe_checkpoint(run, "b" * 64) == \
        (None, "checkpoint of another configuration (ignored)")
    assert load_checkpoint(run, PPOClass, None, "b" * 64) == \
        (None, "checkpoint of another configuration (ignored)")
    (ck / "state.json").write_text(json.dumps({**state, "replay_buffer": True}))
    assert describe_checkpoint(run, "a" * 64) == (None, "incomplete checkpoint (ignored)")
    (ck / "state.json").write_text("{")
    assert describe_checkpoint(run, "a" * 64)[0] is None
    assert describe_checkpoint(tmp_path / "none", "a" * 64) == (None, "no checkpoint")


def test_force_trains_again_from_step_0_without_the_checkpoint(tmp_path, monkeypatch,
                                                               capsys):
    cfg = _config(tmp_path, {**PPO, "total_timesteps": 128, "eval_freq": 64})
    root = tmp_path / "runs"
    with monkeypatch.context() as m:
        _interrupt_at(m, 64)
        with pytest.raises(TrainingInterrupted):
            train_many.main(_argv("ppo", cfg, root, 0))  # 0: a checkpoint on Ctrl-C only
    run = root / "ppo_duffingideal_s0"
    assert json.loads((run / CHECKPOINT_DIR / "state.json").read_text())["step"] == 0
    capsys.readouterr()
    assert train_many.main([*_argv("ppo", cfg, root, 0), "--force"]) == 0
    out = capsys.readouterr().out
    assert "--force, training it again from step 0" in out and "resuming" not in out
    assert "[eval] step 0" in out and not (run / CHECKPOINT_DIR).exists()


@pytest.mark.slow  # three SAC trainings of a few hundred steps
def test_sac_resumes_with_its_replay_buffer(tmp_path, monkeypatch, capsys):
    """SAC: the replay buffer is in the checkpoint; the resumed run reaches the same total
    with the same validation steps as the run that was not interrupted, the validations
    before the checkpoint equal, the later ones not (new episodes from the resume point)."""
    cfg = _config(tmp_path, SAC)
    assert train_many.main(_argv("sac", cfg, tmp_path / "full", 128)) == 0
    root = tmp_path / "runs"
    with monkeypatch.context() as m:
        _interrupt_at(m, 256)
        with pytest.raises(TrainingInterrupted, match="checkpoint at step 256"):
            train_many.main(_argv("sac", cfg, root, 128))
    run = root / "sac_duffingideal_s0"
    state = json.loads((run / CHECKPOINT_DIR / "state.json").read_text())
    assert state["step"] == 256 and state["replay_buffer"] is True
    assert (run / CHECKPOINT_DIR / "replay_buffer.pkl").is_file()
    assert train_many.main(_argv("sac", cfg, root, 128)) == 0
    full = _curve(tmp_path / "full" / run.name)
    resumed = _curve(run)
    assert [s for s, *_ in resumed] == [s for s, *_ in full] == [0, 256, 512, 768]
    assert resumed[:2] == full[:2]
    assert json.loads((run / "config.json").read_text())["timesteps"] == 768
