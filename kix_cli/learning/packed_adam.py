"""torch's foreach Adam and gradient clipping, bit for bit, on packed buffers.

On CPU, torch's foreach optimiser ops fall back to a loop over the tensors, each op
wrapping its scalar into a tensor again for every tensor: a step of the skills' CNN
(14 tensors) runs about 130 small kernels. :class:`PackedAdam` keeps each moment of
every parameter in one contiguous buffer (``state[p]["exp_avg"]`` and
``"exp_avg_sq"`` are views into it, ``"step"`` a view into one vector of counters), so
a step is one kernel per operation over every weight, plus one gather of the
gradients and one add of the updates into the weights.

The arithmetic is torch's, in torch's order, element by element: the moments'
``lerp_``, ``mul_`` and ``addcmul_``, the square root divided by the bias correction
plus ``eps``, and ``value * exp_avg / denominator`` added to the weight (what
``addcdiv_`` computes). Elementwise kernels give each element the same bits whatever
tensor it sits in; ``tests/test_optim.py`` holds the packed step and clipping to
torch's own over many steps, with restored state and uneven step counts.

Anything else (several parameter groups, a parameter without a gradient this step,
amsgrad, weight decay, maximize, capturable, a closure, non-contiguous or
non-float32 tensors) takes torch's own step, which updates the same state tensors in
place.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from typing import Any

import torch
from torch.optim import optimizer as torch_optimizer


class PackedAdam(torch.optim.Adam):
    """``torch.optim.Adam(params, lr, eps=eps, foreach=True)`` whose plain steps run on
    packed buffers (see the module docstring). Its ``state_dict`` is torch's Adam's,
    so checkpoints load into either."""

    def __init__(self, params: Iterable[torch.nn.Parameter], lr: float, eps: float = 1e-5):
        super().__init__(params, lr=lr, eps=eps, foreach=True)
        self._packing: _Packing | None = None

    def packing(self) -> _Packing | None:
        """The packed buffers when a packed step applies now, else None. The packing
        is rebuilt after ``load_state_dict`` (which replaces the state)."""
        if len(self.param_groups) != 1:
            return None
        group = self.param_groups[0]
        if (
            group["amsgrad"]
            or group["weight_decay"]
            or group["maximize"]
            or group["capturable"]
            or group["differentiable"]
            or group["fused"]
            or group["foreach"] is False
            or not isinstance(group["lr"], float)
            or not all(isinstance(b, float) for b in group["betas"])
        ):
            return None
        params: list[torch.Tensor] = group["params"]
        for p in params:
            if p.grad is None:  # torch leaves such a parameter (and its counter) alone
                return None
        packing = self._packing
        if packing is None or not packing.holds(params, self.state):
            packing = self._packing = _Packing.build(params, self.state)
        return packing

    @torch.no_grad()
    def step(self, closure: Callable[[], float] | None = None) -> float | None:  # type: ignore[override]
        packing = None if closure is not None else self.packing()
        if packing is None:
            return super().step(closure)
        grads = packing.gather_grads()
        if grads is None:
            return super().step(closure)
        packing.adam_step(self.param_groups[0], grads)
        return None

    def zero_grad(self, set_to_none: bool = True) -> None:
        """torch's ``zero_grad``; with ``set_to_none`` (every learner's) a plain loop,
        without the profiler range and compiler guard torch wraps it in (1.2 against
        9.8 µs a call on the skills' CNN)."""
        if not set_to_none:
            super().zero_grad(set_to_none=False)
            return
        for group in self.param_groups:
            for p in group["params"]:
                p.grad = None

    def has_step_hooks(self) -> bool:
        """Whether a step hook (this optimiser's or a global one) is registered:
        ``clip_and_step`` then goes through torch's step, which runs them."""
        hooks = (
            getattr(self, "_optimizer_step_pre_hooks", None),
            getattr(self, "_optimizer_step_post_hooks", None),
            getattr(torch_optimizer, "_global_optimizer_pre_hooks", None),
            getattr(torch_optimizer, "_global_optimizer_post_hooks", None),
        )
        return any(hooks)


def clip_and_step(
    optimizer: torch.optim.Optimizer, parameters: Sequence[torch.Tensor], max_norm: float
) -> None:
    """``clip_grad_norm_(parameters, max_norm, foreach=True)`` then
    ``optimizer.step()``. When ``optimizer`` is a :class:`PackedAdam` over exactly
    ``parameters`` (in order), with no step hooks, and a packed step applies, the
    gradients are gathered once and clipped and stepped on in the packed buffer; the
    parameters' ``.grad`` then keep the unclipped values (nothing reads them before
    the next ``zero_grad``)."""
    packing = None
    if isinstance(optimizer, PackedAdam) and not optimizer.has_step_hooks():
        packing = optimizer.packing()
    grads = None
    if packing is not None and packing.covers(parameters):
        grads = packing.gather_grads()
    if grads is None:
        torch.nn.utils.clip_grad_norm_(parameters, max_norm, foreach=True)
        optimizer.step()
        return
    assert packing is not None
    with torch.no_grad():
        # torch's _get_total_norm and _clip_grads_with_norm_, on the same values.
        norms = torch._foreach_norm(packing.grad_pieces, 2.0)
        total = torch.linalg.vector_norm(torch.stack(norms), 2.0)
        grads.mul_(torch.clamp(float(max_norm) / (total + 1e-6), max=1.0))
        packing.adam_step(optimizer.param_groups[0], grads)


class _Packing:
    """One parameter group's packed moments, counters and work buffers, and the views
    the optimiser's state holds."""

    def __init__(
        self,
        params: list[torch.Tensor],
        state: dict[torch.Tensor, dict[str, Any]],
        moments: tuple[torch.Tensor, torch.Tensor],
        steps: torch.Tensor,
    ) -> None:
        self.params = params
        self.state = state
        self.entries = [state[p] for p in params]
        self.sizes = [p.numel() for p in params]
        self.exp_avg, self.exp_avg_sq = moments
        self.steps = steps
        self._sizes_tensor = torch.tensor(self.sizes)
        # Work buffers, overwritten by every step; the update's views (one per
        # parameter, made once) are what is added to the weights.
        self._denominator = torch.empty_like(self.exp_avg)
        self._update = torch.empty_like(self.exp_avg)
        self._update_views = [u.view_as(p) for u, p in zip(self.split(self._update), params)]
        self._grads = torch.empty_like(self.exp_avg)
        self.grad_pieces = self.split(self._grads)  # each gradient's part, flat

    @classmethod
    def build(
        cls, params: list[torch.Tensor], state: dict[torch.Tensor, dict[str, Any]]
    ) -> _Packing | None:
        """Pack the parameters' state (torch's fresh state where there is none yet), or
        None where a packed step cannot reproduce torch's."""
        for p in params:
            if p.dtype != torch.float32 or p.layout is not torch.strided:
                return None
            if p.device.type != "cpu" or not p.is_contiguous():
                return None
            entry = state[p]
            if entry and not (
                set(entry) == {"step", "exp_avg", "exp_avg_sq"}
                and entry["step"].dtype == torch.float32
                and entry["step"].dim() == 0
                and entry["exp_avg"].shape == p.shape
                and entry["exp_avg_sq"].shape == p.shape
            ):
                return None
        moments = tuple(
            torch.cat(
                [state[p][key].reshape(-1) if state[p] else torch.zeros(p.numel()) for p in params]
            )
            for key in ("exp_avg", "exp_avg_sq")
        )
        # torch's fresh counter is a float32 0-dim tensor (``_get_scalar_dtype()``).
        steps = torch.tensor(
            [float(state[p]["step"]) if state[p] else 0.0 for p in params], dtype=torch.float32
        )
        offset = 0
        for index, p in enumerate(params):
            size = p.numel()
            entry = state[p]
            entry["step"] = steps[index]
            entry["exp_avg"] = moments[0][offset : offset + size].view_as(p)
            entry["exp_avg_sq"] = moments[1][offset : offset + size].view_as(p)
            offset += size
        return cls(list(params), state, (moments[0], moments[1]), steps)

    def holds(self, params: list[torch.Tensor], state: dict[torch.Tensor, dict[str, Any]]) -> bool:
        """Whether the optimiser's state and parameters are still the packed ones
        (``load_state_dict`` replaces the state, ``add_param_group`` the groups)."""
        if state is not self.state or len(params) != len(self.params):
            return False
        return all(
            p is mine and state.get(p) is entry
            for p, mine, entry in zip(params, self.params, self.entries)
        )

    def covers(self, parameters: Sequence[torch.Tensor]) -> bool:
        """Whether ``parameters`` are exactly the packed ones, in order."""
        return len(parameters) == len(self.params) and all(
            a is b for a, b in zip(parameters, self.params)
        )

    def split(self, packed: torch.Tensor) -> list[torch.Tensor]:
        return list(packed.split(self.sizes))

    def gather_grads(self) -> torch.Tensor | None:
        """Every gradient, in the packing's gradient buffer (overwritten by every
        gather); None unless all are dense float32."""
        grads = [p.grad for p in self.params]
        for grad in grads:
            if grad is None or grad.layout is not torch.strided or grad.dtype != torch.float32:
                return None
        return torch.cat([grad.reshape(-1) for grad in grads], out=self._grads)  # type: ignore[union-attr]

    def adam_step(self, group: dict[str, Any], grads: torch.Tensor) -> None:
        """torch's ``_multi_tensor_adam`` (no amsgrad, weight decay or maximize, not
        capturable), each operation over the packed buffers."""
        beta1, beta2 = group["betas"]
        lr, eps = group["lr"], group["eps"]
        self.steps.add_(1.0)
        self.exp_avg.lerp_(grads, 1 - beta1)
        self.exp_avg_sq.mul_(beta2)
        self.exp_avg_sq.addcmul_(grads, grads, value=1 - beta2)
        counts = self.steps.tolist()
        first = counts[0]
        if all(count == first for count in counts):
            bias_correction2_sqrt: float | torch.Tensor = (1 - beta2**first) ** 0.5
            step_size: float | torch.Tensor = (lr / (1 - beta1**first)) * -1
        else:
            # Counters part when a step left a parameter out (no gradient): each
            # tensor's own corrections, in float32 as torch casts its scalars.
            bias_correction2_sqrt = self._per_element([(1 - beta2**c) ** 0.5 for c in counts])
            step_size = self._per_element([(lr / (1 - beta1**c)) * -1 for c in counts])
        denominator = torch.sqrt(self.exp_avg_sq, out=self._denominator)
        denominator.div_(bias_correction2_sqrt)
        denominator.add_(eps)
        # addcdiv_ computes self + value * tensor1 / tensor2, in that order.
        torch.mul(self.exp_avg, step_size, out=self._update).div_(denominator)
        torch._foreach_add_(self.params, self._update_views)

    def _per_element(self, values: list[float]) -> torch.Tensor:
        return torch.tensor(values, dtype=torch.float32).repeat_interleave(self._sizes_tensor)
