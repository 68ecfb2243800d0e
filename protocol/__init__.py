"""The wire contract shared by the firmware and the plant emulator.

``wmr.dbc`` is the single source of truth for every frame; :mod:`protocol.codec`
encodes and decodes them on the hot path; :mod:`protocol.bus` opens python-can
buses (the embedded default, SocketCAN, or anything python-can knows);
:mod:`protocol.configtools` turns TOML into frozen dataclasses with strict checks.
"""
