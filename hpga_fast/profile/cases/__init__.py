"""Kernel variant benchmark cases, one module per kernel (``python -m hpga_fast.profile variants``).

Each module defines

- ``SHAPES``: the shapes (tags or tuples) every case runs at;
- ``bench_cases()``: ``[(name, reference_fn, candidate_fn, make_inputs)]``, where
  ``make_inputs(shape, dtype, device)`` returns ``(args, kwargs)`` for both callables;
- ``bytes_floor(shape, dtype, ...)``: the bytes any implementation must move (the roofline).

``--modules`` of the ``variants`` command names these modules (``attention,equi_linear,...``).
"""
