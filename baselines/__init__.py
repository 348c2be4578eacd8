"""Reference agents of the fblin_gym benchmark and their configurations.

Every agent exposes stable-baselines3's ``predict(obs, state, episode_start,
deterministic)`` on a batch of observations; :mod:`baselines.registry` maps the names
used by ``fblin-gym evaluate --agent NAME`` to factories.
"""
