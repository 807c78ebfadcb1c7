"""Warp tape <-> torch.autograd bridge: run Warp launches as one differentiable torch op.

:func:`warp_call` wraps a function that launches Warp kernels (``fn(ins, outs, requires_grad)``)
as a :class:`torch.autograd.Function`:

- forward: the torch inputs are viewed zero-copy as Warp arrays (``wp.from_torch``), outputs are
  fresh torch tensors viewed the same way. When grad mode is on and any input requires grad, the
  launches are recorded on a private ``wp.Tape`` and every array gets its own gradient buffer;
  otherwise no tape, no gradient buffers and no copies.
- backward: the incoming output gradients seed the output adjoints, ``tape.backward()`` runs,
  the input adjoints are returned to torch and the tape is cleared and its adjoints zeroed
  (``tape.reset()``).

Each call owns its arrays and tape, so a rollout of many calls keeps every step's values for its
own backward pass: ``fn`` must allocate its intermediates (e.g. Newton ``State`` buffers) per call,
with ``requires_grad`` as passed to it, and must not keep state between calls. Backward through a
call runs once (no ``retain_graph``).

On CUDA the launches run on torch's current stream, so no extra synchronisation is needed.
"""

from __future__ import annotations

from contextlib import nullcontext
from dataclasses import dataclass
from typing import Any, Callable

import torch
import warp as wp

__all__ = ["WarpOp", "warp_call", "torch_stream"]


@dataclass(frozen=True)
class WarpOp:
    """A Warp computation with fixed array types.

    fn: ``fn(ins: list[wp.array], outs: list[wp.array], requires_grad: bool) -> None``; launches
        kernels that read ``ins`` and write every element of ``outs``.
    in_dtypes: Warp dtype of each input (e.g. ``wp.float32`` for a ``[N, 13]`` tensor viewed as a
        2-D array, ``wp.vec3`` for a ``[N, 3]`` tensor viewed as ``N`` vectors).
    out_specs: ``(torch shape, Warp dtype)`` of each output.
    """

    fn: Callable[[list, list, bool], None]
    in_dtypes: tuple[Any, ...]
    out_specs: tuple[tuple[tuple[int, ...], Any], ...]


def torch_stream(device: torch.device):
    """Context in which Warp work on ``device`` runs on torch's current stream (no-op on CPU)."""
    return wp.ScopedStream(wp.stream_from_torch(device)) if device.type == "cuda" else nullcontext()


class _WarpFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, op: WarpOp, grad_enabled: bool, *inputs: torch.Tensor):
        needs = tuple(grad_enabled and n for n in ctx.needs_input_grad[2:])
        record = any(needs)
        device = inputs[0].device
        ins, in_grads = [], []
        for t, dtype, need in zip(inputs, op.in_dtypes, needs):
            t = t.detach().contiguous()
            g = torch.zeros_like(t) if need else None
            ins.append(wp.from_torch(t, dtype=dtype, grad=g, requires_grad=need))
            in_grads.append(g)
        outs_t, outs, out_grads = [], [], []
        for shape, dtype in op.out_specs:
            t = torch.empty(shape, dtype=torch.float32, device=device)
            g = torch.zeros_like(t) if record else None
            outs_t.append(t)
            outs.append(wp.from_torch(t, dtype=dtype, grad=g, requires_grad=record))
            out_grads.append(g)
        tape = wp.Tape() if record else None
        with torch_stream(device), (tape if record else nullcontext()):
            op.fn(ins, outs, record)
        if record:
            # arrays referenced by the recorded launches stay alive with the tape
            ctx.warp = (tape, ins, outs, in_grads, out_grads)
        else:
            ctx.mark_non_differentiable(*outs_t)
        return tuple(outs_t)

    @staticmethod
    def backward(ctx, *grad_outputs: torch.Tensor):
        if getattr(ctx, "warp", None) is None:
            raise RuntimeError("warp_call: backward ran twice through one step (retain_graph is not supported)")
        tape, _ins, _outs, in_grads, out_grads = ctx.warp
        ctx.warp = None
        for g, go in zip(out_grads, grad_outputs):
            if go is not None:
                g.copy_(go)
        with torch_stream(out_grads[0].device):
            tape.backward()
            grads = [None if g is None else g.clone() for g in in_grads]
            tape.reset()  # zeroes every adjoint the tape touched (in_grads too: hence the clones)
        return (None, None, *grads)


def warp_call(op: WarpOp, *inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Run ``op`` on torch ``inputs`` (float32, same device) as one differentiable torch op.

    Returns the output tensors (shapes from ``op.out_specs``). Gradients flow to every input that
    requires grad; see the module docstring for the rules ``op.fn`` must follow.
    """
    if len(inputs) != len(op.in_dtypes):
        raise ValueError(f"inputs: got {len(inputs)} tensors; accepted: {len(op.in_dtypes)} (op.in_dtypes)")
    for k, t in enumerate(inputs):
        if not isinstance(t, torch.Tensor) or t.dtype != torch.float32:
            raise ValueError(f"inputs[{k}]: got {getattr(t, 'dtype', type(t))}; accepted: torch.float32 tensor")
        if t.device != inputs[0].device:
            raise ValueError(f"inputs[{k}]: on {t.device}; accepted: all inputs on {inputs[0].device}")
    # inside forward grad mode is off and needs_input_grad ignores torch.no_grad(): read it here
    return _WarpFunction.apply(op, torch.is_grad_enabled(), *inputs)
