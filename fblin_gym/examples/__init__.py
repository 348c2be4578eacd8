"""Worked examples that register their own tasks (``fblin-gym … fblin_gym.examples.MOD:ID``)."""
