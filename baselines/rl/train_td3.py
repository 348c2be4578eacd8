"""TD3 (stable-baselines3) on an fblin_gym environment, cleanrl-style.

Usage::

    python -m baselines.rl.train_td3 --config baselines/configs/rl_td3.json --seed 0

Every field of :class:`Args` is a command-line option (``--help``).  Artefacts go to
``runs/rl/{run}/`` unless ``--out-dir`` says otherwise.  Exploration:
Gaussian action noise of standard deviation ``action_noise`` (in units of the
normalised action).
"""

from __future__ import annotations

from dataclasses import dataclass

from ..cli import require, run
from .config import MAX_TIMESTEPS, CommonArgs, arg_field, parse_args
from .training import train

PROG = "python -m baselines.rl.train_td3"


@dataclass
class Args(CommonArgs):
    """TD3 on fblin_gym (shared fields: baselines.rl.config.CommonArgs)."""

    total_timesteps: int = arg_field("environment steps (agent samples) to train", 200_000)
    learning_rate: float = arg_field("Adam learning rate", 1e-3)
    buffer_size: int = arg_field("replay buffer size (transitions)", 200_000, ge=1, le=10**7)
    learning_starts: int = arg_field("random-action steps before the first update", 5_000,
                                     ge=0, le=MAX_TIMESTEPS)
    batch_size: int = arg_field("minibatch size", 256, ge=1, le=10**7)
    tau: float = arg_field("target network soft-update rate", 0.005, gt=0, le=1)
    train_freq: int = arg_field("environment steps between updates", 4, ge=1, le=10**7)
    gradient_steps: int = arg_field("gradient steps per update", 1, ge=-1, le=10_000)
    policy_delay: int = arg_field("critic updates per actor update", 2, ge=1, le=10_000)
    action_noise: float = arg_field("std of the Gaussian exploration noise (normalised action)",
                                    0.1, ge=0, le=10)
    target_policy_noise: float = arg_field("std of the target policy smoothing noise", 0.2,
                                           ge=0, le=10)
    target_noise_clip: float = arg_field("clip of the target policy smoothing noise", 0.5,
                                         ge=0, le=10)


def build(args: Args):
    """The SB3 TD3 model for ``args`` (returns a function of the training VecEnv)."""
    import numpy as np
    from stable_baselines3 import TD3
    from stable_baselines3.common.noise import NormalActionNoise

    def build_model(venv):
        noise = None
        if args.action_noise > 0:
            noise = NormalActionNoise(np.zeros(1), args.action_noise * np.ones(1))
        return TD3("MlpPolicy", venv, learning_rate=args.learning_rate,
                   buffer_size=args.buffer_size, learning_starts=args.learning_starts,
                   batch_size=args.batch_size, tau=args.tau, gamma=args.gamma,
                   train_freq=args.train_freq, gradient_steps=args.gradient_steps,
                   action_noise=noise, policy_delay=args.policy_delay,
                   target_policy_noise=args.target_policy_noise,
                   target_noise_clip=args.target_noise_clip,
                   policy_kwargs={"net_arch": list(args.net_arch)},
                   seed=args.seed, device="cpu", verbose=args.verbose)

    return build_model


def main(argv: list[str] | None = None) -> dict:
    """Train TD3 as configured on the command line; returns the saved config."""
    args = parse_args(Args, argv, prog=PROG)
    for module in ("stable_baselines3", "torch"):
        require(module, PROG)
    return train("td3", args, build(args))


if __name__ == "__main__":
    raise SystemExit(run(main, prog=PROG))
