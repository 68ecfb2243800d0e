"""The wire contract shared by the firmware and the plant emulator.

``wmr.dbc`` is the single source of truth for every frame; :mod:`protocol.frametable`
holds their identifiers, :mod:`protocol.codec` (ODrive's CANSimple frames) and
:mod:`protocol.telemetry` (the project's own) encode and decode them on the hot path,
:mod:`protocol.framekinds` classifies what a node receives; :mod:`protocol.bus` opens python-can
buses (the embedded default, SocketCAN, or anything python-can knows);
:mod:`protocol.configtools` turns TOML into frozen dataclasses with strict checks.
"""
