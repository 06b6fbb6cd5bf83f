"""Adam for the learner's networks, without torch.optim.Adam's start-up cost.

torch.optim.Optimizer's methods (add_param_group, zero_grad, state_dict...) are wrapped to
keep torch.compile out, and the first call imports torch._dynamo: 1.7 CPU-s on this machine,
a third of a learner node's start. This class holds the same state and calls the same
functional step, `torch.optim.adam.adam` (fused or single-tensor, as chosen), so its updates
are bit for bit those of `torch.optim.Adam(params, lr, fused=fused)`, and its state_dict has
torch's layout: checkpoints written with either load into the other.
Only what the learner uses is here: Adam's defaults (betas 0.9/0.999, eps 1e-8, no weight
decay, no amsgrad), one parameter group.
"""
from __future__ import annotations

from typing import Any, Iterable

import torch
from torch.optim.adam import adam

BETAS = (0.9, 0.999)
EPS = 1e-8


class Adam:
    """Adam over one group of parameters; `fused` selects torch's fused kernel (one call per
    step for all tensors) or its single-tensor loop, as torch.optim.Adam's flag does."""

    def __init__(self, params: Iterable[torch.Tensor], lr: float, fused: bool = False) -> None:
        self.params = list(params)
        if not self.params:
            raise ValueError("Adam got an empty parameter list")
        if not lr >= 0.0:
            raise ValueError(f"Adam's learning rate must be >= 0, got {lr}")
        self.lr = float(lr)
        self.fused = fused
        # Per parameter, created at its first step (as torch does): (step, exp_avg, exp_avg_sq).
        self.state: dict[int, dict[str, torch.Tensor]] = {}

    def zero_grad(self, set_to_none: bool = True) -> None:
        for p in self.params:
            if p.grad is None:
                continue
            if set_to_none:
                p.grad = None
            else:
                p.grad.detach_().zero_()

    def _step_tensor(self, p: torch.Tensor) -> torch.Tensor:
        # torch keeps a fused optimizer's step count on the parameter's device, else on CPU.
        return torch.zeros((), dtype=torch.float32, device=p.device if self.fused else "cpu")

    @torch.no_grad()
    def step(self) -> None:
        indices = [i for i, p in enumerate(self.params) if p.grad is not None]
        if not indices:
            return
        for i in indices:
            if i not in self.state:
                p = self.params[i]
                self.state[i] = {"step": self._step_tensor(p),
                                 "exp_avg": torch.zeros_like(p, memory_format=torch.preserve_format),
                                 "exp_avg_sq": torch.zeros_like(p, memory_format=torch.preserve_format)}
        adam([self.params[i] for i in indices],
             [self.params[i].grad for i in indices],
             [self.state[i]["exp_avg"] for i in indices],
             [self.state[i]["exp_avg_sq"] for i in indices],
             [],
             [self.state[i]["step"] for i in indices],
             foreach=False, fused=self.fused, capturable=False, differentiable=False,
             grad_scale=None, found_inf=None, has_complex=False, amsgrad=False,
             beta1=BETAS[0], beta2=BETAS[1], lr=self.lr, weight_decay=0.0, eps=EPS,
             maximize=False)

    def state_dict(self) -> dict[str, Any]:
        """torch.optim.Adam's layout: {'state': {index: {...}}, 'param_groups': [{...}]}."""
        group = {"lr": self.lr, "betas": BETAS, "eps": EPS, "weight_decay": 0.0,
                 "amsgrad": False, "maximize": False, "foreach": None, "capturable": False,
                 "differentiable": False, "fused": self.fused or None,
                 "decoupled_weight_decay": False, "params": list(range(len(self.params)))}
        return {"state": {i: dict(s) for i, s in self.state.items()}, "param_groups": [group]}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Restores a state_dict of this class or of torch.optim.Adam (one group, the same
        number and shapes of parameters); checked before anything changes."""
        groups = state_dict["param_groups"]
        if len(groups) != 1 or len(groups[0]["params"]) != len(self.params):
            raise ValueError(f"optimizer state of {[len(g['params']) for g in groups]} "
                             f"parameters in {len(groups)} group(s); this one has "
                             f"{len(self.params)} in 1")
        loaded: dict[int, dict[str, torch.Tensor]] = {}
        for position, index in enumerate(groups[0]["params"]):
            saved = state_dict["state"].get(index)
            if saved is None:
                continue
            p = self.params[position]
            for key in ("exp_avg", "exp_avg_sq"):
                if tuple(saved[key].shape) != tuple(p.shape):
                    raise ValueError(f"optimizer state {key} of parameter {position} has shape "
                                     f"{tuple(saved[key].shape)}, the parameter {tuple(p.shape)}")
            step = self._step_tensor(p)
            step.fill_(float(saved["step"]))
            loaded[position] = {"step": step,
                                "exp_avg": saved["exp_avg"].to(p.device, p.dtype).clone(),
                                "exp_avg_sq": saved["exp_avg_sq"].to(p.device, p.dtype).clone()}
        self.lr = float(groups[0]["lr"])
        self.state = loaded
