"""Adam as one fused kernel per device and dtype, without ``torch.optim.Optimizer``.

Written by hand because torch.optim imports ``torch._dynamo`` the first time an optimiser is made (its
``add_param_group`` and ``step`` are wrapped to keep compilation out), and that import is seconds of a
new process's start (docs/BENCHMARKS.md). :class:`FusedAdam` makes the update of
``torch.optim.Adam(fused=True)`` with the same op (``torch._fused_adam_``), keeps its state in the same
form, and saves and loads the same ``state_dict`` (checkpoints of either load into the other). A
GradScaler drives it as it drives torch's fused Adam: the scale and the overflow flag go into the kernel
(no host read), and a step that overflowed leaves weights, moments and step counters as they were.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable

import torch

__all__ = ["FusedAdam"]

# what torch.optim.Adam(fused=True) writes into each group besides these settings
_TORCH_GROUP_KEYS = {
    "amsgrad": False,
    "maximize": False,
    "foreach": None,
    "capturable": False,
    "differentiable": False,
    "fused": True,
    "decoupled_weight_decay": False,
}


class FusedAdam:
    """Adam (L2 weight decay, no AMSGrad) over parameter groups, as ``torch.optim.Adam(fused=True)``.

    Args:
        params: parameters, or groups ``{"params": [...], "lr": ..., ...}`` whose keys override the defaults.
        lr: learning rate.
        betas: the moments' decay rates.
        eps: added to the second moment's square root.
        weight_decay: L2 penalty added to the gradient.

    Attributes:
        param_groups: the groups (dicts with ``params`` and the settings; the trainer scales ``lr`` here).
        state: per parameter, ``step`` (float32 0-d tensor on its device), ``exp_avg``, ``exp_avg_sq``.

    Raises:
        ValueError: for a negative learning rate, eps or weight decay, betas outside [0, 1), a
            parameter given twice, or an empty parameter list.
    """

    _step_supports_amp_scaling = True  # GradScaler hands it grad_scale and found_inf instead of unscaling

    def __init__(
        self,
        params: Iterable,
        lr: float = 1e-3,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
        weight_decay: float = 0.0,
    ):
        self.defaults = {"lr": lr, "betas": tuple(betas), "eps": eps, "weight_decay": weight_decay, **_TORCH_GROUP_KEYS}
        groups = list(params)
        if not groups:
            raise ValueError("FusedAdam: expected at least one parameter, got an empty list")
        if not isinstance(groups[0], dict):
            groups = [{"params": groups}]
        self.param_groups: list[dict] = []
        seen: set[int] = set()
        for g in groups:
            group = {**self.defaults, **g, "params": list(g["params"])}
            _check_settings(group)
            for p in group["params"]:
                if id(p) in seen:
                    raise ValueError("FusedAdam: expected each parameter in one group once, got one twice")
                seen.add(id(p))
            self.param_groups.append(group)
        self.state: dict[torch.Tensor, dict[str, torch.Tensor]] = {}

    def zero_grad(self, set_to_none: bool = True) -> None:
        """Drop (or zero, ``set_to_none=False``) every parameter's gradient."""
        for group in self.param_groups:
            for p in group["params"]:
                if p.grad is None:
                    continue
                if set_to_none:
                    p.grad = None
                else:
                    p.grad.detach_().zero_()

    @torch.no_grad()
    def step(self) -> None:
        """One Adam update of every parameter that has a gradient (the others keep their state)."""
        grad_scale = getattr(self, "grad_scale", None)  # set by a GradScaler for this step
        found_inf = getattr(self, "found_inf", None)
        for group in self.param_groups:
            buckets: dict[tuple, tuple[list, list, list, list, list]] = defaultdict(lambda: ([], [], [], [], []))
            for p in group["params"]:
                if p.grad is None:
                    continue
                if p.grad.is_sparse:
                    raise RuntimeError("FusedAdam: expected dense gradients, got a sparse one")
                s = self.state.get(p)
                if s is None:
                    s = self.state[p] = {
                        "step": torch.zeros((), dtype=torch.float32, device=p.device),
                        "exp_avg": torch.zeros_like(p, memory_format=torch.preserve_format),
                        "exp_avg_sq": torch.zeros_like(p, memory_format=torch.preserve_format),
                    }
                bucket = buckets[(p.device, p.dtype)]
                for lst, t in zip(bucket, (p, p.grad, s["exp_avg"], s["exp_avg_sq"], s["step"])):
                    lst.append(t)
            beta1, beta2 = group["betas"]
            for (device, _), (ps, grads, avgs, avg_sqs, steps) in buckets.items():
                scale = None if grad_scale is None else grad_scale.to(device, non_blocking=True)
                inf = None if found_inf is None else found_inf.to(device, non_blocking=True)
                torch._foreach_add_(steps, 1)
                torch._fused_adam_(
                    ps,
                    grads,
                    avgs,
                    avg_sqs,
                    [],
                    steps,
                    amsgrad=False,
                    lr=group["lr"],
                    beta1=beta1,
                    beta2=beta2,
                    weight_decay=group["weight_decay"],
                    eps=group["eps"],
                    maximize=False,
                    grad_scale=scale,
                    found_inf=inf,
                )
                if inf is not None:  # an overflowed step does not count
                    torch._foreach_sub_(steps, [inf] * len(steps))

    def state_dict(self) -> dict:
        """The state in ``torch.optim.Adam``'s form: parameters by their index across the groups.

        Returns:
            ``{"state": {index: {"step", "exp_avg", "exp_avg_sq"}}, "param_groups": [settings + "params": [indices]]}``
            (the tensors themselves, not copies, as torch's).
        """
        index: dict[int, int] = {}
        groups = []
        for g in self.param_groups:
            packed = {k: v for k, v in g.items() if k != "params"}
            packed["params"] = [index.setdefault(id(p), len(index)) for p in g["params"]]
            groups.append(packed)
        state = {index[id(p)]: dict(s) for p, s in self.state.items()}
        return {"state": state, "param_groups": groups}

    def load_state_dict(self, state_dict: dict) -> None:
        """Load a state of this class or of ``torch.optim.Adam`` made for the same parameter groups.

        Its tensors are copied onto each parameter's device (moments in its dtype, the step counter in
        float32), and each group's settings (``lr`` among them) replace the current ones.

        Args:
            state_dict: what :meth:`state_dict` (or torch's Adam) returned.

        Raises:
            ValueError: for another number of groups, or a group of another size.
            KeyError: for a state without ``state`` or ``param_groups``.
        """
        saved_groups = state_dict["param_groups"]
        if len(saved_groups) != len(self.param_groups):
            raise ValueError(
                f"FusedAdam: expected {len(self.param_groups)} parameter group(s), "
                f"the loaded state has {len(saved_groups)}"
            )
        for i, (g, sg) in enumerate(zip(self.param_groups, saved_groups)):
            if len(g["params"]) != len(sg["params"]):
                raise ValueError(
                    f"FusedAdam: expected parameter group {i} of {len(g['params'])} parameter(s), "
                    f"the loaded state's has {len(sg['params'])}"
                )
        params = {k: p for g, sg in zip(self.param_groups, saved_groups) for k, p in zip(sg["params"], g["params"])}
        state = {}
        for k, s in state_dict["state"].items():
            p = params.get(k)
            if p is None:
                raise ValueError(f"FusedAdam: the loaded state names parameter {k!r}, which no group holds")
            state[p] = {
                name: v.to(dtype=torch.float32 if name == "step" else p.dtype, device=p.device).clone()
                for name, v in s.items()
            }
        self.param_groups = [{**sg, "params": g["params"]} for g, sg in zip(self.param_groups, saved_groups)]
        self.state = state


def _check_settings(group: dict) -> None:
    """Raise ValueError for settings Adam has no meaning for."""
    b1, b2 = group["betas"]
    if group["lr"] < 0 or group["eps"] < 0 or group["weight_decay"] < 0 or not (0 <= b1 < 1 and 0 <= b2 < 1):
        raise ValueError(
            "FusedAdam: expected lr, eps, weight_decay >= 0 and betas in [0, 1), got "
            f"lr={group['lr']}, eps={group['eps']}, weight_decay={group['weight_decay']}, betas={group['betas']}"
        )
