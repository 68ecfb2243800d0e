"""The pure controller core: no I/O, no clock. See :class:`firmware.core.controller.Controller`."""
