"""Replay: the firmware core re-run on a recorded CAN log, compared step by step."""
