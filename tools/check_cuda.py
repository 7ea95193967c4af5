"""Check every fastev_kernels op on CUDA against its torch reference (forward and backward).

    python tools/check_cuda.py [--size small|bench]

The CPU tests (tests/kernels) cover the CPU backends; this is their counterpart for a GPU
machine, where Taichi must be initialised for CUDA in its own process. Each check prints
``PASS`` or ``FAIL`` with the largest difference seen; the exit status is the number of failures.
"""
from __future__ import annotations

import argparse
import sys
import time
import traceback

import torch

DEV = "cuda"


def _close(name: str, a: torch.Tensor, b: torch.Tensor, rtol: float = 1e-4, atol_rel: float = 1e-5) -> float:
    """assert_close with an absolute tolerance scaled by the reference's magnitude; returns max |a - b|."""
    scale = max(1.0, b.abs().max().item()) if b.numel() else 1.0
    torch.testing.assert_close(a, b, rtol=rtol, atol=atol_rel * scale, msg=lambda m: f"{name}: {m}")
    return (a - b).abs().max().item() if a.numel() else 0.0


def _table_grad_against_float64(x: torch.Tensor,  # [N, 3] positions the gradients were taken at
                                table: torch.Tensor, resolutions: torch.Tensor,
                                g: torch.Tensor,   # [N, L*F] the output gradient both were given
                                gt: torch.Tensor,  # [L, T, F] the kernel's table gradient
                                rt: torch.Tensor,  # [L, T, F] the float32 reference's table gradient
                                name: str) -> float:
    """The kernel's table gradient held to a float64 reference, allowed 10 % more error than the float32
    reference has, plus 1e-5 of the gradient's largest value (atomics add in any order); returns the kernel's
    largest error. The float32 reference is no exact yardstick: its trilinear weights come from p * res -
    cell rounded to float32 (at res ~ 2000 an error of ~1e-4 of a weight, times |g| and a few points per
    entry), which the GPU may fuse into one exact operation -- on an H100 this put 16 of 16.7 M entries
    2.9e-4 apart, beyond a 1e-5-of-the-maximum tolerance (2026-12-21)."""
    from fastev_kernels.hash_encoding import _hash_encode_reference

    x64, t64 = x.detach().double(), table.detach().double().requires_grad_()
    (rt64,) = torch.autograd.grad(_hash_encode_reference(x64, t64, resolutions), [t64], g.double())
    err_kernel = (gt.double() - rt64).abs().max().item()
    err_ref32 = (rt.double() - rt64).abs().max().item()
    if not err_kernel <= 1.1 * err_ref32 + 1e-5 * max(1.0, rt64.abs().max().item()):
        raise AssertionError(f"{name}: kernel {err_kernel:.3g} from the float64 reference, the float32 "
                             f"reference {err_ref32:.3g}")
    return err_kernel


def check_hash_encoding(n: int) -> str:
    from fastev_kernels.hash_encoding import HashGridEncoding, _hash_encode_reference, hash_encode

    torch.manual_seed(0)
    enc = HashGridEncoding(init_scale=1.0).to(DEV)
    x = torch.rand(n, 3, device=DEV) * 1.2 - 0.1  # some points outside the unit cube
    x[:4] = torch.tensor([[0.0, 0, 0], [1, 1, 1], [0.5, 0.25, 1.0], [1 / 16, 2 / 16, 3 / 16]], device=DEV)
    x1, x2 = x.clone().requires_grad_(), x.clone().requires_grad_()
    out = hash_encode(x1, enc.table, enc.resolutions)
    ref = _hash_encode_reference(x2, enc.table, enc.resolutions)
    g = torch.randn_like(out)
    gt, gp = torch.autograd.grad(out, [enc.table, x1], g)
    rt, rp = torch.autograd.grad(ref, [enc.table, x2], g)
    # d(output)/d(position) jumps across cell borders (trilinear weights are only C0): a point within
    # float32 rounding of a border at any level may fall in the other cell on the GPU, so positions are
    # compared off the borders only. There, the float32 rounding of the local coordinate (p * res - cell,
    # which the GPU may fuse into one exact operation) times the resolution (up to 2048) already moves
    # the gradient by ~1 (measured on an H100: 1 % of the coordinates beyond a 1e-5-of-the-maximum
    # tolerance, twice, after lost updates were ruled out): both float32 results are held to a float64
    # reference, and the kernel must be no further from it than the float32 reference (+ 10 %).
    p = x.clamp(0.0, 1.0)
    near = torch.zeros_like(p, dtype=torch.bool)
    for res in enc.resolutions.tolist():
        f = p * float(res)
        near |= (f - torch.round(f)).abs() < 1e-3
    off = ~near.any(dim=1)
    x3 = x.double().requires_grad_()
    ref64 = _hash_encode_reference(x3, enc.table.double(), enc.resolutions)
    (rp64,) = torch.autograd.grad(ref64, [x3], g.double())
    err_kernel = (gp[off].double() - rp64[off]).abs().max().item()
    err_ref32 = (rp[off].double() - rp64[off]).abs().max().item()
    if not err_kernel <= 1.1 * err_ref32 + 1e-6:
        raise AssertionError(f"grad positions (off cell borders): kernel {err_kernel:.3g} from the float64 "
                             f"reference, the float32 reference {err_ref32:.3g}")
    d = [_close("forward", out, ref),
         _table_grad_against_float64(x, enc.table, enc.resolutions, g, gt, rt, "grad table")]
    return (f"{n} points, max diff fwd {d[0]:.2e}, table against float64 {d[1]:.2e}; positions off cell borders "
            f"({int(off.sum())} points): max |error| against float64 {err_kernel:.3g} (float32 reference "
            f"{err_ref32:.3g}, gradient scale {rp64[off].abs().max().item():.3g})")


def check_hash_half_reads(n: int) -> str:
    """The float16-read forward against the straight-through reference, and its gradients."""
    from fastev_kernels.hash_encoding import HashGridEncoding, _hash_encode_reference, hash_encode

    torch.manual_seed(1)
    enc = HashGridEncoding(init_scale=1.0).to(DEV)
    x = torch.rand(n, 3, device=DEV)
    out = hash_encode(x, enc.table, enc.resolutions, True)
    ref = _hash_encode_reference(x, enc.table, enc.resolutions, True)
    g = torch.randn_like(out)
    (gt,) = torch.autograd.grad(out, [enc.table], g)
    (rt,) = torch.autograd.grad(ref, [enc.table], g)
    # the table's gradient does not depend on the table's values (straight through the float16 reads)
    d = [_close("forward (fp16 reads)", out, ref),
         _table_grad_against_float64(x, enc.table, enc.resolutions, g, gt, rt, "grad table (fp16 reads)")]
    gap = (out - hash_encode(x, enc.table, enc.resolutions)).abs().max().item()
    return f"{n} points, max diff fwd {d[0]:.2e}, table against float64 {d[1]:.2e}; from the float32 reads {gap:.2e}"


def check_patch_gradient(n: int) -> str:
    from fastev_kernels.patch_grad import _patch_gradient_reference, patch_gradient

    torch.manual_seed(1)
    v = torch.randn(n, 3, 3, 2, device=DEV, requires_grad=True)
    gx, gy = patch_gradient(v)
    rx, ry = _patch_gradient_reference(v)
    a, b = torch.randn_like(gx), torch.randn_like(gy)
    gk = torch.autograd.grad((gx, gy), v, (a, b))[0]
    gr = torch.autograd.grad((rx, ry), v, (a, b))[0]
    d = [_close("gx", gx, rx), _close("gy", gy, ry), _close("grad", gk, gr)]
    return f"{n} patches 3x3x2, max diff {max(d):.2e}"


def check_marching(rays: int) -> str:
    from fastev_kernels.marching import _march_rays_reference, march_rays
    from fastev_kernels.occupancy import OccupancyGrid

    differ = total = 0
    for seed in range(6):
        torch.manual_seed(seed)
        grid = OccupancyGrid([-1, -0.5, -1, 1, 1.5, 0.5], resolution=[8, 16, 32][seed % 3],
                             n_cascades=[1, 2, 3][seed % 3]).to(DEV)
        grid.density.copy_((torch.rand_like(grid.density) < 0.3).float())
        grid._rebuild()
        o = torch.randn(rays, 3, device=DEV)
        o = o / o.norm(dim=1, keepdim=True) * (3.0 if seed % 2 else 0.5)
        d = torch.randn(rays, 3, device=DEV)
        d = d / d.norm(dim=1, keepdim=True)
        kw = dict(near=0.05, far=20.0, step_size=0.013, jitter=torch.rand(rays, device=DEV),
                  cone_angle=0.0 if seed % 4 < 2 else 0.02, max_samples_per_ray=300)
        a, b = march_rays(o, d, grid, **kw), _march_rays_reference(o, d, grid, **kw)
        differ += int((a.packed_info[:, 1] != b.packed_info[:, 1]).sum())
        total += b.t_starts.numel()
        same = a.packed_info[:, 1] == b.packed_info[:, 1]
        if same.all():
            _close("t_starts", a.t_starts, b.t_starts, atol_rel=1e-6)
    # fp32 ray-box arithmetic on another chip may move a sample across a cell border: allow 0.1 %
    if differ > 0.001 * rays * 6:
        raise AssertionError(f"{differ} of {rays * 6} rays got another sample count than the reference")
    return f"{rays * 6} rays, {total} samples, {differ} rays with another count"


def check_compositing(rays: int, per_ray: int = 64) -> str:
    from fastev_kernels.compositing import _composite_reference, composite

    torch.manual_seed(2)
    n = rays * per_ray
    info = torch.stack((torch.arange(rays) * per_ray, torch.full((rays,), per_ray)), 1).int().to(DEV)
    ts = (1 + 0.01 * torch.arange(per_ray)).repeat(rays).to(DEV)
    te = ts + 0.01
    s = (50 * torch.rand(n, device=DEV)).requires_grad_()
    v = torch.rand(n, 3, device=DEV).requires_grad_()
    gc = torch.randn(rays, 3, device=DEV)
    outs = []
    for fn in (composite, _composite_reference):
        c, depth, op, w = fn(s, v, ts, te, info)
        loss = (c * gc).sum() + depth.sum() + op.sum() + (w ** 2).sum()
        outs.append((c, depth, op, w, *torch.autograd.grad(loss, (s, v))))
    names = ("color", "depth", "opacity", "weights", "grad sigma", "grad values")
    d = [_close(k, a, b, rtol=1e-3, atol_rel=1e-4) for k, a, b in zip(names, *outs)]
    return f"{n} samples, max diff {max(d):.2e}"


def check_event_warp(n: int) -> str:
    from fastev_kernels.event_warp import _warp_events_reference, param_count, warp_events

    g = torch.Generator(device=DEV).manual_seed(3)
    windows, h, w = 8, 60, 80
    xs, ys = torch.rand(n, device=DEV, generator=g) * w, torch.rand(n, device=DEV, generator=g) * h
    dts, wts = torch.rand(n, device=DEV, generator=g) - 0.5, torch.ones(n, device=DEV)
    ids = torch.sort(torch.randint(0, windows, (n,), device=DEV, generator=g, dtype=torch.int32)).values
    report = []
    for model, scale, grid in (("translation", 10.0, (1, 1)), ("homography", 0.05, (1, 1)), ("patch_flow", 10.0, (2, 3)),
                               ("grid_flow", 10.0, (5, 7))):
        p = torch.randn(windows, param_count(model, grid), device=DEV, generator=g) * scale
        go = torch.randn(windows, h, w, device=DEV, generator=g)
        res = []
        for fn in (warp_events, _warp_events_reference):
            pp = p.clone().requires_grad_()
            iwe = fn(xs, ys, dts, wts, ids, pp, model=model, height=h, width=w, patch_grid=grid)
            res.append((iwe, torch.autograd.grad(iwe, pp, go)[0]))
        report.append(max(_close(f"{model} iwe", res[0][0], res[1][0], rtol=1e-3, atol_rel=1e-4),
                          _close(f"{model} grad", res[0][1], res[1][1], rtol=1e-3, atol_rel=1e-3)))
    return f"{n} events, {len(report)} models, max diff {max(report):.2e}"


def check_occupancy_update() -> str:
    from fastev_kernels.occupancy import OccupancyGrid

    grid = OccupancyGrid([-1, -1, -1, 1, 1, 1], resolution=32, n_cascades=2).to(DEV)
    ball = lambda p: 100.0 * (p.norm(dim=-1) < 0.5).float()  # noqa: E731 - a sphere of density 100 / m
    for step in range(grid.warmup_steps + 2):
        grid.update(step, ball, step_size=0.01)
    inside = grid.query(torch.tensor([[0.0, 0, 0], [0.1, -0.2, 0.1]], device=DEV))
    outside = grid.query(torch.tensor([[0.9, 0.9, 0.9], [1.8, 0, 0]], device=DEV))
    if not bool(inside.all()) or bool(outside.any()):
        raise AssertionError(f"occupancy of a ball: inside {inside.tolist()}, outside {outside.tolist()}")
    return f"occupied fraction {grid.occupancy_fraction():.4f}"


def check_occupancy_walk(rays: int) -> str:
    from fastev_kernels.occupancy import OccupancyGrid, _touched_cells_kernel, _touched_cells_reference

    differ = total = 0
    for seed in range(3):
        torch.manual_seed(seed)
        grid = OccupancyGrid([-1, -0.5, -1, 1, 1.5, 0.5], resolution=[16, 32, 64][seed], n_cascades=[1, 2, 3][seed]).to(DEV)
        o = torch.randn(rays, 3, device=DEV) * 3.0
        d = torch.nn.functional.normalize(torch.randn(rays, 3, device=DEV), dim=1)
        a, b = _touched_cells_kernel(grid, o, d, 0.05, 20.0), _touched_cells_reference(grid, o, d, 0.05, 20.0)
        differ += int((a != b).sum())
        total += int(b.sum())
    # fp32 arithmetic on another chip may move a visiting point across a cell face: allow 0.1 %
    if differ > 0.001 * total:
        raise AssertionError(f"{differ} of {total} touched cells differ from the reference")
    return f"{rays * 3} rays, {total} cells touched, {differ} differ"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", choices=("small", "bench"), default="bench")
    p.add_argument("--device", default="cuda", help="cuda (default); cpu runs the same checks on the CPU backends")
    args = p.parse_args(argv)
    global DEV
    DEV = args.device
    if DEV == "cuda" and not torch.cuda.is_available():
        print("no CUDA device visible: nothing to check (the CPU backends are covered by tests/kernels)")
        return 0
    big = args.size == "bench"
    checks = [("hash_encoding", lambda: check_hash_encoding(2 ** 18 if big else 4096)),
              ("hash_half_reads", lambda: check_hash_half_reads(2 ** 18 if big else 4096)),
              ("patch_gradient", lambda: check_patch_gradient(2 ** 16 if big else 512)),
              ("marching", lambda: check_marching(2000)),
              ("compositing", lambda: check_compositing(4096 if big else 256)),
              ("event_warp", lambda: check_event_warp(2 ** 16 if big else 4096)),
              ("occupancy_update", check_occupancy_update),
              ("occupancy_walk", lambda: check_occupancy_walk(2000 if big else 200))]
    print(f"device: {torch.cuda.get_device_name() if DEV == 'cuda' else 'cpu'}", flush=True)
    failures = 0
    for name, fn in checks:
        t0 = time.perf_counter()
        try:
            msg = fn()
            if DEV == "cuda":
                torch.cuda.synchronize()
            print(f"PASS {name:18s} {msg}  ({time.perf_counter() - t0:.1f} s)", flush=True)
        except Exception as e:  # report every check, then fail
            failures += 1
            print(f"FAIL {name:18s} {type(e).__name__}: {e}", flush=True)
            traceback.print_exc(file=sys.stdout)
    return failures


if __name__ == "__main__":
    from fastev.errors import run_reporting_errors

    sys.exit(run_reporting_errors("check_cuda.py", main))
