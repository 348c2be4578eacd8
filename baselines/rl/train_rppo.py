"""Recurrent PPO (sb3-contrib's ``RecurrentPPO``, an LSTM policy) on an fblin_gym environment.

Usage::

    python -m baselines.rl.train_rppo \
        --config baselines/configs/rl_rppo_res_duffingperturbed.json --seed 0

The fields are PPO's (:mod:`baselines.rl.train_ppo`) plus the LSTM's size.  The policy
carries a hidden state from sample to sample, so it can infer the plant it acts on from
the history of its observations (as ``mpc-ukf-robust`` estimates its model error online);
the ``sb3`` agent keeps that state per sub-environment and resets it at each episode start.
Needs ``pip install "fblin-gym[rl]"`` (sb3-contrib).
"""

from __future__ import annotations

from dataclasses import dataclass

from baselines.cli import require, run
from baselines.rl.config import arg_field, parse_args
from baselines.rl.train_ppo import Args as PPOArgs
from baselines.rl.training import train

PROG = "python -m baselines.rl.train_rppo"


@dataclass
class Args(PPOArgs):
    """RecurrentPPO on fblin_gym (PPO's fields, baselines.rl.train_ppo.Args, plus the LSTM)."""

    lstm_hidden_size: int = arg_field("hidden units of the policy's (and value's) LSTM", 64,
                                      ge=1, le=4096)

    def validate(self) -> None:
        """Raise ValueError for out-of-range fields (gSDE is not supported)."""
        super().validate()
        if self.use_sde:
            raise ValueError("use_sde is not supported with rppo")


def build(args: Args):
    """The sb3-contrib RecurrentPPO model for ``args`` (a function of the training VecEnv)."""
    from sb3_contrib import RecurrentPPO

    if args.use_sde:
        raise ValueError("use_sde is not supported with rppo")
    if int(args.lstm_hidden_size) < 1:
        raise ValueError(f"lstm_hidden_size must be >= 1, got {args.lstm_hidden_size}")

    def build_model(venv):
        return RecurrentPPO(
            "MlpLstmPolicy", venv, learning_rate=args.learning_rate, n_steps=args.n_steps,
            batch_size=args.batch_size, n_epochs=args.n_epochs, gamma=args.gamma,
            gae_lambda=args.gae_lambda, clip_range=args.clip_range, ent_coef=args.ent_coef,
            vf_coef=args.vf_coef, max_grad_norm=args.max_grad_norm,
            policy_kwargs={"net_arch": list(args.net_arch), "log_std_init": args.log_std_init,
                           "lstm_hidden_size": int(args.lstm_hidden_size)},
            seed=args.seed, device="cpu", verbose=args.verbose)

    return build_model


def main(argv: list[str] | None = None) -> dict:
    """Train RecurrentPPO as configured on the command line; returns the saved config."""
    args = parse_args(Args, argv, prog=PROG)
    for module in ("stable_baselines3", "torch", "sb3_contrib"):
        require(module, PROG)
    return train("rppo", args, build(args))


if __name__ == "__main__":
    raise SystemExit(run(main, prog=PROG))
