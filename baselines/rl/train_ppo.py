"""PPO (stable-baselines3) on an fblin_gym environment, cleanrl-style.

Usage::

    python -m baselines.rl.train_ppo --config baselines/configs/rl_ppo.json --seed 0

Every field of :class:`Args` is a command-line option (``--help`` lists them with their
defaults); ``--config`` loads a JSON file of field values first.  Artefacts go to
``runs/rl/{run}/`` unless ``--out-dir`` says otherwise (``baselines/trained/{run}`` to
commit a run; see :mod:`baselines.rl.policy`).
"""

from __future__ import annotations

from dataclasses import dataclass

from ..cli import require, run
from .config import CommonArgs, arg_field, parse_args
from .training import train

PROG = "python -m baselines.rl.train_ppo"


@dataclass
class Args(CommonArgs):
    """PPO on fblin_gym (shared fields: baselines.rl.config.CommonArgs)."""

    total_timesteps: int = arg_field("environment steps (agent samples) to train", 1_000_000)
    n_envs: int = arg_field("parallel training environments (DummyVecEnv)", 8)
    n_steps: int = arg_field("steps per environment per rollout (rollout = n_steps·n_envs)", 512,
                             ge=1, le=10**7)
    batch_size: int = arg_field("minibatch size", 256, ge=1, le=10**7)
    n_epochs: int = arg_field("passes over each rollout", 10, ge=1, le=10_000)
    gae_lambda: float = arg_field("GAE λ", 0.95, ge=0, le=1)
    clip_range: float = arg_field("PPO clipping parameter", 0.2, gt=0, le=1e3)
    ent_coef: float = arg_field("entropy bonus coefficient", 0.0, ge=0, le=1e3)
    vf_coef: float = arg_field("value-loss coefficient", 0.5, ge=0, le=1e3)
    max_grad_norm: float = arg_field("gradient clipping norm", 0.5, gt=0, le=1e6)
    log_std_init: float = arg_field("initial log standard deviation of the Gaussian policy", -1.0,
                                    ge=-20, le=5)
    use_sde: bool = arg_field("generalised state-dependent exploration (gSDE): smooth noise, "
                              "resampled every sde_sample_freq steps", False)
    sde_sample_freq: int = arg_field("steps between gSDE noise draws (-1: once per rollout)", -1,
                                     ge=-1, le=10**7)


def build(args: Args):
    """The SB3 PPO model for ``args`` (returns a function of the training VecEnv)."""
    from stable_baselines3 import PPO

    def build_model(venv):
        return PPO("MlpPolicy", venv, learning_rate=args.learning_rate, n_steps=args.n_steps,
                   batch_size=args.batch_size, n_epochs=args.n_epochs, gamma=args.gamma,
                   gae_lambda=args.gae_lambda, clip_range=args.clip_range,
                   ent_coef=args.ent_coef, vf_coef=args.vf_coef,
                   max_grad_norm=args.max_grad_norm, use_sde=args.use_sde,
                   sde_sample_freq=args.sde_sample_freq,
                   policy_kwargs={"net_arch": list(args.net_arch),
                                  "log_std_init": args.log_std_init},
                   seed=args.seed, device="cpu", verbose=args.verbose)

    return build_model


def main(argv: list[str] | None = None) -> dict:
    """Train PPO as configured on the command line; returns the saved config."""
    args = parse_args(Args, argv, prog=PROG)
    for module in ("stable_baselines3", "torch"):
        require(module, PROG)
    return train("ppo", args, build(args))


if __name__ == "__main__":
    raise SystemExit(run(main, prog=PROG))
