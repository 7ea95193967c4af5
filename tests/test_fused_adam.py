"""fastev.model.fused_adam: the update, the state and the GradScaler handling of torch.optim.Adam(fused=True),
and a training process that never imports torch._dynamo."""

from __future__ import annotations

import copy
import json
import subprocess
import sys

import pytest
import torch

from conftest import TINY_TRAIN
from fastev.model.fused_adam import FusedAdam

SETTINGS = {"lr": 1e-2, "betas": (0.9, 0.99), "eps": 1e-15}


def _params(seed: int = 0) -> list[torch.nn.Parameter]:
    g = torch.Generator().manual_seed(seed)
    return [torch.nn.Parameter(torch.randn(shape, generator=g)) for shape in ((4, 3), (7,), (2, 2, 2))]


def _groups(params):
    # two groups with their own settings, as the hashgrid model's table and networks
    return [{"params": params[:1], "weight_decay": 0.0}, {"params": params[1:], "weight_decay": 1e-2, "lr": 3e-3}]


def _grads(params, step: int, skip_last: bool = False):
    g = torch.Generator().manual_seed(100 + step)
    for i, p in enumerate(params):
        p.grad = None if skip_last and i == len(params) - 1 else torch.randn(p.shape, generator=g)


def _pair():
    a, b = _params(), _params()
    return a, b, FusedAdam(_groups(a), **SETTINGS), torch.optim.Adam(_groups(b), fused=True, **SETTINGS)


def test_the_update_is_torchs_fused_adam_bit_for_bit():
    a, b, ours, theirs = _pair()
    for step in range(6):
        for params, opt in ((a, ours), (b, theirs)):
            _grads(params, step, skip_last=step == 2)  # a parameter without a gradient keeps its state
            opt.step()
    for p, q in zip(a, b):
        assert torch.equal(p, q)
    for p, q in zip(a, b):
        for key in ("step", "exp_avg", "exp_avg_sq"):
            assert torch.equal(ours.state[p][key], theirs.state[q][key]), key
    assert float(ours.state[a[-1]]["step"]) == 5.0  # the step without its gradient did not count


def test_state_dicts_load_both_ways_and_continue_alike():
    a, b, ours, theirs = _pair()
    for step in range(3):
        for params, opt in ((a, ours), (b, theirs)):
            _grads(params, step)
            opt.step()
    mine, torchs = ours.state_dict(), theirs.state_dict()
    assert [set(g) for g in mine["param_groups"]] == [set(g) for g in torchs["param_groups"]]
    assert mine["param_groups"] == torchs["param_groups"]
    # torch's state into ours, ours into torch's, then both continue as the originals do
    c, d = _params(), _params()
    with torch.no_grad():
        for src, dst in ((b, c), (a, d)):
            for p, q in zip(src, dst):
                q.copy_(p)
    ours2, theirs2 = FusedAdam(_groups(c), **SETTINGS), torch.optim.Adam(_groups(d), fused=True, **SETTINGS)
    ours2.load_state_dict(copy.deepcopy(torchs))  # as from a checkpoint: torch's load keeps the tensors it is given
    theirs2.load_state_dict(copy.deepcopy(mine))
    for step in range(3, 5):
        for params, opt in ((a, ours), (c, ours2), (d, theirs2)):
            _grads(params, step)
            opt.step()
    for p, q, r in zip(a, c, d):
        assert torch.equal(p, q) and torch.equal(p, r)


def test_a_loaded_learning_rate_replaces_the_configured_one():
    a, _, ours, _ = _pair()
    state = ours.state_dict()
    state["param_groups"][1]["lr"] = 1e-5
    fresh = FusedAdam(_groups(_params()), **SETTINGS)
    fresh.load_state_dict(state)
    assert [g["lr"] for g in fresh.param_groups] == [1e-2, 1e-5]


@pytest.mark.parametrize("overflow", [False, True], ids=["finite", "an inf gradient"])
def test_a_grad_scaler_drives_it_as_torchs(overflow):
    a, b, ours, theirs = _pair()
    results = []
    for params, opt in ((a, ours), (b, theirs)):
        scaler = torch.amp.GradScaler("cpu", init_scale=2.0**10)
        for step in range(3):
            opt.zero_grad(set_to_none=True)
            loss = sum((p * (k + 1)).sum() for k, p in enumerate(params)) * (step + 1)
            scaler.scale(loss).backward()
            if overflow and step == 1:
                params[0].grad[0, 0] = float("inf")
            scaler.step(opt)
            scaler.update()
        results.append((params, opt, scaler.get_scale()))
    (pa, oa, sa), (pb, ob, sb) = results
    assert sa == sb
    for p, q in zip(pa, pb):
        assert torch.equal(p, q)
        assert torch.equal(oa.state[p]["step"], ob.state[q]["step"])
    assert float(oa.state[pa[0]]["step"]) == (2.0 if overflow else 3.0)  # the skipped step does not count


def test_zero_grad_and_bad_settings():
    p = _params()
    opt = FusedAdam(p, lr=1e-3)
    _grads(p, 0)
    opt.zero_grad(set_to_none=False)
    assert all(torch.equal(q.grad, torch.zeros_like(q)) for q in p)
    opt.zero_grad()
    assert all(q.grad is None for q in p)
    with pytest.raises(ValueError, match="betas"):
        FusedAdam(p, lr=1e-3, betas=(0.9, 1.0))
    with pytest.raises(ValueError, match="once"):
        FusedAdam([{"params": p}, {"params": p[:1]}])
    with pytest.raises(ValueError, match="at least one"):
        FusedAdam([])


def test_a_state_of_other_groups_is_refused_by_name():
    _, _, ours, _ = _pair()
    state = ours.state_dict()
    with pytest.raises(ValueError, match="1 parameter group.*has 2"):
        FusedAdam(_params(), **SETTINGS).load_state_dict(state)
    other = _params()
    with pytest.raises(ValueError, match="group 1 of 1 parameter"):
        FusedAdam([{"params": other[:1]}, {"params": other[1:2]}], **SETTINGS).load_state_dict(state)


def test_training_in_a_new_process_never_imports_torch_dynamo(tiny_scene, tmp_path):
    # torch.optim imports torch._dynamo when an optimiser is made: seconds of a run's start
    code = (
        "import json, sys\n"
        "from pathlib import Path\n"
        "from fastev.config import load_config\n"
        "from fastev.train.trainer import Trainer\n"
        f"cfg = load_config([], {json.dumps(TINY_TRAIN)})\n"
        f"Trainer(Path({str(tiny_scene)!r}), cfg, Path({str(tmp_path / 'run')!r})).run()\n"
        "print(json.dumps('torch._dynamo' in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    assert json.loads(out.stdout.strip().splitlines()[-1]) is False
