"""The plant emulator: robot physics (:mod:`plant_emulator.physics`), ODrive-like
axes and the CAN node. Imports only :mod:`protocol`, never :mod:`firmware`.
"""
