"""The parts of :mod:`hpga_fast.config`, one concern each: the shared names and value check
(``common``), the sections ``data``, ``model``, ``diffusion``, ``train`` and ``eval``, and the
presets as data (``presets``). Import them from :mod:`hpga_fast.config`, which re-exports them
and holds :class:`~hpga_fast.config.Config` and the loading.
"""
