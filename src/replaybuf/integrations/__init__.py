"""Adapters for the RL libraries users already run (stable-baselines3, Tianshou).

Each adapter imports its library when it is imported itself, never from
``import replaybuf``.
"""
