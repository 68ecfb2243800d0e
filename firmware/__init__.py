"""The controller firmware: pure core (:mod:`firmware.core`) and CAN node.

``firmware`` imports only :mod:`protocol` (and numpy/filterpy/python-can): it must
be deployable without the plant emulator.
"""
