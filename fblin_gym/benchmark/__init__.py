"""Evaluation protocol, result records and leaderboard rendering."""
