"""SAC (stable-baselines3) on an fblin_gym environment, cleanrl-style.

Usage::

    python -m baselines.rl.train_sac --config baselines/configs/rl_sac.json --seed 0

Every field of :class:`Args` is a command-line option (``--help``).  Artefacts go to
``runs/rl/{run}/`` unless ``--out-dir`` says otherwise.  Off-policy updates
dominate the cost on CPU: ``train_freq`` environment steps are collected between
``gradient_steps`` updates (default 1 update per 4 steps, see docs/rl.md).
"""

from __future__ import annotations

from dataclasses import dataclass

from fblin_gym._validate import as_float

from ..cli import require, run
from .config import MAX_TIMESTEPS, CommonArgs, arg_field, parse_args
from .training import train

PROG = "python -m baselines.rl.train_sac"


@dataclass
class Args(CommonArgs):
    """SAC on fblin_gym (shared fields: baselines.rl.config.CommonArgs)."""

    total_timesteps: int = arg_field("environment steps (agent samples) to train", 200_000)
    buffer_size: int = arg_field("replay buffer size (transitions)", 200_000, ge=1, le=10**7)
    learning_starts: int = arg_field("random-action steps before the first update", 5_000,
                                     ge=0, le=MAX_TIMESTEPS)
    batch_size: int = arg_field("minibatch size", 256, ge=1, le=10**7)
    tau: float = arg_field("target network soft-update rate", 0.005, gt=0, le=1)
    train_freq: int = arg_field("environment steps between updates", 4, ge=1, le=10**7)
    gradient_steps: int = arg_field("gradient steps per update", 1, ge=-1, le=10_000)
    ent_coef: str = arg_field("entropy coefficient ('auto' or 'auto_0.1' learns it, or a number)",
                              "auto")
    target_entropy: str = arg_field("target entropy ('auto' → -dim(action), or a number)", "auto")
    log_std_init: float = arg_field("initial log std of the policy (with zero_init: "
                                    "state-independent at the start)", -1.0, ge=-20, le=5)
    use_sde: bool = arg_field("generalised state-dependent exploration (gSDE)", False)
    sde_sample_freq: int = arg_field("steps between gSDE noise draws (-1: once per rollout)", -1,
                                     ge=-1, le=10**7)

    def validate(self) -> None:
        """Raise ValueError for out-of-range fields (also ``ent_coef``, ``target_entropy``)."""
        super().validate()
        ent = self.ent_coef
        if ent.startswith("auto"):
            rest = ent.removeprefix("auto")
            if rest:
                if not rest.startswith("_"):
                    raise ValueError(f"ent_coef must be 'auto', 'auto_X' (X > 0: the initial "
                                     f"value) or a number > 0, got {ent!r}")
                as_float("ent_coef's initial value (auto_X)", _number(rest[1:]), gt=0, le=1e3)
        else:
            as_float("ent_coef (a number, 'auto' or 'auto_X')", _number(ent), gt=0, le=1e3)
        if self.target_entropy != "auto":
            as_float("target_entropy ('auto' or a number)", _number(self.target_entropy),
                     ge=-1e3, le=1e3)


def _number(text: str):
    """``text`` as a float, or ``text`` itself (refused by ``as_float``, naming it)."""
    try:
        return float(text)
    except ValueError:
        return text


def build(args: Args):
    """The SB3 SAC model for ``args`` (returns a function of the training VecEnv)."""
    from stable_baselines3 import SAC

    ent = args.ent_coef if args.ent_coef.startswith("auto") else float(args.ent_coef)
    tgt = args.target_entropy if args.target_entropy == "auto" else float(args.target_entropy)

    def build_model(venv):
        return SAC("MlpPolicy", venv, learning_rate=args.learning_rate,
                   buffer_size=args.buffer_size, learning_starts=args.learning_starts,
                   batch_size=args.batch_size, tau=args.tau, gamma=args.gamma,
                   train_freq=args.train_freq, gradient_steps=args.gradient_steps,
                   ent_coef=ent, target_entropy=tgt, use_sde=args.use_sde,
                   sde_sample_freq=args.sde_sample_freq,
                   policy_kwargs={"net_arch": list(args.net_arch)},
                   seed=args.seed, device="cpu", verbose=args.verbose)

    return build_model


def main(argv: list[str] | None = None) -> dict:
    """Train SAC as configured on the command line; returns the saved config."""
    args = parse_args(Args, argv, prog=PROG)
    for module in ("stable_baselines3", "torch"):
        require(module, PROG)
    return train("sac", args, build(args), log_std_init=args.log_std_init)


if __name__ == "__main__":
    raise SystemExit(run(main, prog=PROG))
