"""Replay: a recorded episode published back over Zenoh at its recorded timing (player.py)."""
