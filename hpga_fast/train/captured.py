"""A whole training step (forward, backward, clip, AdamW) replayed as one CUDA graph.

hPGA-DP's P-GATr parts are launch-bound: hundreds of small kernels per step, each moving a few MB.
Captured once and replayed, the step costs the GPU time of its kernels without the Python and
launch overhead (on an H200, hPGA-U on Stack: 35.4 ms eager, 2026-12-15, vs 9.65 ms captured,
2026-12-17; ``profiling/README.md``, "Training step and MET per network"). Used by the trainer
(``--train.cuda_graph=true``) and by ``python -m hpga_fast.profile model --graph``.

What capture needs, and how the callers provide it:

- fixed shapes and no host syncs in the step: the batch is copied into static buffers, the
  decoder loss runs on every row with a 0/1 weight (``diffusion.decode_masked_only=false``, the
  same loss value), and `sync_probe` turns any remaining sync into an error that names it;
- optimizer state and learning rate on the device: `capturable_adamw` (fused, ``capturable``,
  one lr tensor per group, which ``LambdaLR`` updates in place between replays);
- random numbers from the default CUDA generator (graph-safe: each replay advances its offset);
- autotuning and JIT compilation before capture: the first ``warmup`` steps run eagerly on a
  side stream (they are real training steps).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

__all__ = ["CaptureError", "CapturedStep", "capturable_adamw", "resolve_cuda_graph", "sync_probe"]


class CaptureError(RuntimeError):
    """The training step cannot be captured as a CUDA graph (it syncs with the host)."""


def resolve_cuda_graph(setting: bool | None, device: torch.device, distributed: bool,
                       compiled: bool) -> bool:  # fmt: skip
    """``train.cuda_graph`` resolved: an explicit true / false as given; the default (None) on
    where a captured step can run: one process on a CUDA device, without ``torch.compile``."""
    if setting is not None:
        return bool(setting)
    return device.type == "cuda" and not distributed and not compiled


def capturable_adamw(
    param_groups: list[dict], lr: float, betas: tuple[float, float], device: torch.device
) -> torch.optim.AdamW:
    """Fused AdamW whose step can be captured (state and per-group lr tensors on ``device``)."""
    groups = [dict(g, lr=torch.tensor(float(g.get("lr", lr)), device=device)) for g in param_groups]
    return torch.optim.AdamW(
        groups,
        lr=float(lr),
        betas=tuple(betas),
        capturable=True,
        fused=True,
    )


def sync_probe(fn: Callable[[], Any]) -> str | None:
    """Run ``fn`` once with CUDA host syncs turned into errors; the error text, or None."""
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        fn()
    except Exception as exc:  # noqa: BLE001 - the text is the result
        return f"{type(exc).__name__}: {exc}"[:400]
    finally:
        torch.cuda.set_sync_debug_mode(0)
    torch.cuda.synchronize()
    return None


class CapturedStep:
    """Runs ``body(static_batch)`` eagerly ``warmup`` times, then as a replayed CUDA graph.

    Parameters
    ----------
    body : callable(batch dict) -> outputs
        One whole step including ``loss.backward()`` and ``optimizer.step()``; returns tensors
        (e.g. the detached loss and terms). Replays overwrite them: read them before the next
        call.
    data : dict of (N, ...) CUDA tensors
        The dataset on the device; a step's rows are gathered from it into static buffers.
    batch_size : int
        Rows per step (every call must pass exactly this many indices).
    zero_grad : callable
        ``optimizer.zero_grad(set_to_none=True)``: called before capture so that the captured
        backward writes fresh gradient buffers in the graph's memory pool.
    warmup : int
        Eager steps before capture (autotuning, JIT compilation, optimizer state).

    Calling it with ``idx (batch_size,)`` (int64 on the data's device) runs one training step and
    returns ``body``'s outputs; ``load(idx)`` then ``run()`` does the same in two parts.
    """

    def __init__(
        self,
        body: Callable[[dict[str, torch.Tensor]], Any],
        data: dict[str, torch.Tensor],
        batch_size: int,
        zero_grad: Callable[[], None],
        warmup: int = 3,
    ) -> None:
        dev = next(iter(data.values())).device
        if dev.type != "cuda":
            raise ValueError(f"a CUDA-graph training step needs CUDA tensors, got device {dev}")
        if warmup < 1:
            raise ValueError(f"warmup must be >= 1 eager step, got {warmup!r}")
        self.body, self.data, self.zero_grad = body, data, zero_grad
        self.batch_size, self.warmup = int(batch_size), int(warmup)
        self.static = {k: v[: self.batch_size].clone() for k, v in data.items()}
        self.graph: torch.cuda.CUDAGraph | None = None
        self.outputs: Any = None
        self.eager_steps = 0
        self._side = torch.cuda.Stream(device=dev)

    def load(self, idx: torch.Tensor) -> None:
        """Copy rows ``idx`` of the data into the static batch (done by ``__call__`` too)."""
        if idx.shape != (self.batch_size,):
            raise ValueError(
                f"a captured step takes exactly {self.batch_size} row indices, "
                f"got shape {tuple(idx.shape)}"
            )
        for k, v in self.data.items():
            torch.index_select(v, 0, idx, out=self.static[k])

    def __call__(self, idx: torch.Tensor) -> Any:
        self.load(idx)
        return self.run()

    def run(self) -> Any:
        """One step on the static batch as it is now (see `load`)."""
        if self.graph is not None:
            self.graph.replay()
            return self.outputs
        cur = torch.cuda.current_stream()
        self._side.wait_stream(cur)
        if self.eager_steps < self.warmup:
            with torch.cuda.stream(self._side):
                if self.eager_steps < self.warmup - 1:
                    out = self.body(self.static)
                else:  # the last eager step doubles as the check that capture can work
                    box: list[Any] = []
                    err = sync_probe(lambda: box.append(self.body(self.static)))
                    if err is not None:
                        raise CaptureError(
                            f"the training step cannot be captured as a CUDA graph (it syncs "
                            f"with the host): {err}"
                        )
                    out = box[0]
            cur.wait_stream(self._side)
            self.eager_steps += 1
            return out
        # Capture this step's body (capturing runs nothing), then replay it for this batch.
        self.zero_grad()
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            self.outputs = self.body(self.static)
        self.graph = graph
        graph.replay()
        return self.outputs
