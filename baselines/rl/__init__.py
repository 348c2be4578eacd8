"""Reinforcement-learning baselines: stable-baselines3 PPO, SAC and TD3 (docs/rl.md).

``train_ppo.py``, ``train_sac.py``, ``train_td3.py`` are the training scripts
(``python -m baselines.rl.train_ppo --help``).  The machinery they share:
:mod:`~baselines.rl.config` (the shared fields, command line and run name),
:mod:`~baselines.rl.observers` (observer features, observation normalisation),
:mod:`~baselines.rl.train_env` (training environments, base law),
:mod:`~baselines.rl.policy` (saved policies and the ``sb3`` agent of the registry),
:mod:`~baselines.rl.callbacks` (validation, progress) and :mod:`~baselines.rl.training`
(the loop).
"""
