"""Reinforcement-learning baselines: stable-baselines3 PPO, SAC and TD3 (docs/rl.md).

``train_ppo.py``, ``train_sac.py``, ``train_td3.py`` are the training scripts
(``python -m baselines.rl.train_ppo --help``); :mod:`baselines.rl.common` holds the
shared machinery and the ``sb3`` agent of the registry.
"""
