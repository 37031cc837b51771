"""Profiling: ``python -m hpga_fast.profile {kernels,variants,model,convergence,ddp} ...``.

``cli`` dispatches; ``kernels`` (per-op benchmark) with its variant ``cases``; ``model`` (training
step timing: ``steps``, ``split``, ``model_report``); ``convergence`` and ``plots``; ``ddp``
(data-parallel scaling); ``paper`` (the paper's numbers); ``common`` (timing, card name, the
``--readme`` block writer). Submodules are imported on use; importing the package is cheap.
"""
