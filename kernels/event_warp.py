"""Event warping with bilinear voting: the image of warped events (IWE) of contrast maximisation.

Each event ``i`` (pixel column ``xs[i]``, row ``ys[i]``, time offset ``dts[i] = t_i - t_ref`` from
the reference time of its window ``window_ids[i]``) is moved back to the reference time by the
motion model of its window, then votes ``weights[i]`` into the four pixels around its warped
position (bilinear weights). Pixel centres sit at integer coordinates: column ``x`` covers
[x - 0.5, x + 0.5). Votes falling outside the image are dropped one by one, so an event at the
border keeps the part of its vote that lands inside.

Motion models (velocity form; ``p = params[window_ids[i]]``; all warps go to the reference time):

``translation`` (K = 2): ``p = (vx, vy)`` in pixels per unit of ``dts``::

    x' = x - dt * vx,   y' = y - dt * vy

``homography`` (K = 8): ``p = (h0, ..., h7)``, the velocity of a homography in normalised image
coordinates ``u = (x - cx) / f``, ``v = (y - cy) / f`` with ``cx = width / 2``, ``cy = height / 2``,
``f = max(width, height)`` (so every ``h`` is of order "image sizes per unit of dt")::

    A = [[h0, h1, h2],
         [h3, h4, h5],
         [h6, h7, 0 ]]
    H(dt) = I - dt * A
    [a, b, c] = H(dt) @ [u, v, 1];   u' = a / c,   v' = b / c
    x' = cx + f * u',   y' = cy + f * v'

An event whose projective depth ``c`` is not positive (``c <= 1e-8``) is dropped. ``h2, h5`` are a
translation (``h2 * f`` pixels per unit of dt), ``h0, h4`` a scaling, ``h1, h3`` a rotation or
shear, ``h6, h7`` the perspective part.

``patch_flow`` (K = 2 * rows * cols): the image is tiled into ``patch_grid = (rows, cols)`` equal
patches; patch ``(r, c)`` holds the pixels with ``floor(y * rows / height) == r`` and
``floor(x * cols / width) == c``. Each patch has its own translation, ``p[2 * (r * cols + c)]`` =
vx and ``p[2 * (r * cols + c) + 1]`` = vy, picked by the event's original (unwarped) position::

    x' = x - dt * vx[patch(x, y)],   y' = y - dt * vy[patch(x, y)]

``grid_flow`` (K = 2 * rows * cols): a smooth flow field, bilinear between ``patch_grid = (rows,
cols)`` nodes that span the image from border to border (node ``(r, c)`` at column
``-0.5 + c * width / (cols - 1)``, row ``-0.5 + r * height / (rows - 1)``; one node on an axis: a
constant along it), node ``(r, c)``'s velocity at ``p[2 * (r * cols + c)]`` (vx) and the next entry
(vy). The field is read at the event's original position, clamped to the image::

    x' = x - dt * vx(x, y),   y' = y - dt * vy(x, y)   (vx, vy bilinear in the nodes)

The backward pass gives the gradient with respect to ``params`` only (events are data), through
the bilinear weights, by a hand-written Warp kernel. All windows go in one launch; on the CPU,
where Warp runs a launch on one core, a batch sorted by window is split at window boundaries into
one launch per torch CPU thread, run concurrently (the same votes, so the same result).
"""

from __future__ import annotations

import functools
import math
from concurrent.futures import ThreadPoolExecutor

import torch
import warp as wp
from torch import Tensor

from . import testing
from .backend import (
    KernelInputError,
    check_int,
    check_tensor,
    ensure_warp,
    first_order_backward,
    force_reference,
    value_checks_enabled,
)

__all__ = ["MODELS", "warp_events", "iwe_contrast", "param_count", "grid_node_weights", "grid_axis_stencil"]

MODELS = ("translation", "homography", "patch_flow", "grid_flow")
_MODEL_ID = {"translation": 0, "homography": 1, "patch_flow": 2, "grid_flow": 3}
_MIN_DEPTH = 1e-8


def param_count(model: str, patch_grid: tuple[int, int] = (1, 1)) -> int:
    """K, the number of motion parameters per window of ``model``.

    Args:
        model: one of :data:`MODELS` (``"translation"``, ``"homography"``, ``"patch_flow"``, ``"grid_flow"``).
        patch_grid: (rows, cols) of patches (patch_flow) or nodes (grid_flow); ignored by the others.

    Returns:
        K: 2 (translation), 8 (homography), ``2 * rows * cols`` (patch_flow, grid_flow).

    Raises:
        KernelInputError: for an unknown ``model``.

    >>> param_count("homography"), param_count("patch_flow", (4, 4))
    (8, 32)
    """
    if model == "translation":
        return 2
    if model == "homography":
        return 8
    if model in ("patch_flow", "grid_flow"):
        return 2 * int(patch_grid[0]) * int(patch_grid[1])
    raise KernelInputError(f"model: expected one of {MODELS}, got {model!r}")


# ---------------------------------------- Warp code (model ids: 0 translation, 1 homography, 2 patch_flow, 3 grid_flow)
# On the CPU backend a form where the motion model read ``params`` inside a branching function and
# each vote was a function with its own bounds check was slow. Now one small function gathers the 8 parameters an
# event needs, the others take and return values, and the kernels write the images themselves, with
# a fast path for the four votes of an event whose neighbours all lie inside.
_vec6 = wp.types.vector(length=6, dtype=float)
_vec8 = wp.types.vector(length=8, dtype=float)
_vec8i = wp.types.vector(length=8, dtype=wp.int32)


@wp.func
def _patch_offset(x: float, y: float, height: int, width: int, rows: int, cols: int) -> int:
    r = wp.clamp(int(wp.floor(y * float(rows) / float(height))), 0, rows - 1)
    c = wp.clamp(int(wp.floor(x * float(cols) / float(width))), 0, cols - 1)
    return 2 * (r * cols + c)


@wp.func
def _node_axis(x: float, size: int, nodes: int) -> wp.vec2:
    # (index of the lower node, fraction towards the next) of position x on an axis of `nodes` nodes
    if nodes == 1:
        return wp.vec2(0.0, 0.0)
    u = wp.clamp((x + 0.5) * float(nodes - 1) / float(size), 0.0, float(nodes - 1))
    i0 = wp.min(wp.floor(u), float(nodes - 2))
    return wp.vec2(i0, u - i0)


@wp.func
def _param_slots(x: float, y: float, model: int, height: int, width: int, rows: int, cols: int):
    # the 8 entries of its window's params that the warp of an event at (x, y) reads, and grid_flow's
    # bilinear fractions (fx, fy): translation / patch_flow (vx, vy) in slots 0, 1 (repeated);
    # homography h0..h7; grid_flow (vx, vy) of the nodes around (x, y), in the order 00, 01, 10, 11
    if model == 1:
        return _vec8i(0, 1, 2, 3, 4, 5, 6, 7), wp.vec2(0.0, 0.0)
    if model == 3:
        cu = _node_axis(x, width, cols)
        rv = _node_axis(y, height, rows)
        r0 = int(rv[0])
        c0 = int(cu[0])
        r1 = wp.min(r0 + 1, rows - 1)
        c1 = wp.min(c0 + 1, cols - 1)
        k00 = 2 * (r0 * cols + c0)
        k01 = 2 * (r0 * cols + c1)
        k10 = 2 * (r1 * cols + c0)
        k11 = 2 * (r1 * cols + c1)
        return _vec8i(k00, k00 + 1, k01, k01 + 1, k10, k10 + 1, k11, k11 + 1), wp.vec2(cu[1], rv[1])
    k = int(0)
    if model == 2:
        k = _patch_offset(x, y, height, width, rows, cols)
    return _vec8i(k, k + 1, k, k + 1, k, k + 1, k, k + 1), wp.vec2(0.0, 0.0)


@wp.func
def _gather_params(params: wp.array2d(dtype=float), w: int, sl: _vec8i) -> _vec8:
    # the 8 entries of window w's params at the slots _param_slots picked
    return _vec8(
        params[w, sl[0]],
        params[w, sl[1]],
        params[w, sl[2]],
        params[w, sl[3]],
        params[w, sl[4]],
        params[w, sl[5]],
        params[w, sl[6]],
        params[w, sl[7]],
    )


@wp.func
def _node_weights(fr: wp.vec2) -> wp.vec4:
    # grid_flow's bilinear weights of the nodes 00, 01, 10, 11 from the fractions (fx, fy)
    fx = fr[0]
    fy = fr[1]
    return wp.vec4((1.0 - fx) * (1.0 - fy), fx * (1.0 - fy), (1.0 - fx) * fy, fx * fy)


@wp.func
def _homography_terms(x: float, y: float, dt: float, p: _vec8, height: int, width: int) -> _vec6:
    # (u, v, a, b, c, f): normalised position, the homogeneous warped point [a, b, c] = H(dt) [u, v, 1], scale f
    f = float(wp.max(width, height))
    u = (x - float(width) * 0.5) / f
    v = (y - float(height) * 0.5) / f
    a = u - dt * (p[0] * u + p[1] * v + p[2])
    b = v - dt * (p[3] * u + p[4] * v + p[5])
    c = 1.0 - dt * (p[6] * u + p[7] * v)
    return _vec6(u, v, a, b, c, f)


@wp.func
def _warp_point(x: float, y: float, dt: float, p: _vec8, fr: wp.vec2, model: int, height: int, width: int) -> wp.vec3:
    # (x', y', ok) from the params p that _param_slots picked; ok = 0 where the warp is undefined or
    # every bilinear neighbour of (x', y') lies outside the image (NaN included)
    xw = float(0.0)
    yw = float(0.0)
    if model == 1:
        h = _homography_terms(x, y, dt, p, height, width)
        if not (h[4] > 1.0e-8):
            return wp.vec3(0.0, 0.0, 0.0)
        xw = float(width) * 0.5 + h[5] * h[2] / h[4]
        yw = float(height) * 0.5 + h[5] * h[3] / h[4]
    elif model == 3:
        nw = _node_weights(fr)
        xw = x - dt * (nw[0] * p[0] + nw[1] * p[2] + nw[2] * p[4] + nw[3] * p[6])
        yw = y - dt * (nw[0] * p[1] + nw[1] * p[3] + nw[2] * p[5] + nw[3] * p[7])
    else:
        xw = x - dt * p[0]
        yw = y - dt * p[1]
    if xw > -1.0 and xw < float(width) and yw > -1.0 and yw < float(height):
        return wp.vec3(xw, yw, 1.0)
    return wp.vec3(0.0, 0.0, 0.0)


@wp.func
def _bilinear_corner(q: wp.vec3) -> wp.vec4:
    # (column, row of the upper-left pixel of the four a warped point votes into, fractions right, down)
    x0 = wp.floor(q[0])
    y0 = wp.floor(q[1])
    return wp.vec4(x0, y0, q[0] - x0, q[1] - y0)


@wp.kernel
def _forward_kernel(
    xs: wp.array(dtype=float),
    ys: wp.array(dtype=float),
    dts: wp.array(dtype=float),
    weights: wp.array(dtype=float),
    wids: wp.array(dtype=wp.int32),
    params: wp.array2d(dtype=float),
    model: int,
    height: int,
    width: int,
    rows: int,
    cols: int,
    iwe: wp.array3d(dtype=float),
):
    i = wp.tid()
    w = int(wids[i])
    if w < 0 or w >= params.shape[0]:
        return
    x = xs[i]
    y = ys[i]
    sl, fr = _param_slots(x, y, model, height, width, rows, cols)
    p = _gather_params(params, w, sl)
    q = _warp_point(x, y, dts[i], p, fr, model, height, width)
    if q[2] == 0.0:
        return
    c = _bilinear_corner(q)
    x0 = int(c[0])
    y0 = int(c[1])
    m = weights[i]
    v00 = m * (1.0 - c[2]) * (1.0 - c[3])
    v01 = m * c[2] * (1.0 - c[3])
    v10 = m * (1.0 - c[2]) * c[3]
    v11 = m * c[2] * c[3]
    if x0 >= 0 and x0 + 1 < width and y0 >= 0 and y0 + 1 < height:
        wp.atomic_add(iwe, w, y0, x0, v00)
        wp.atomic_add(iwe, w, y0, x0 + 1, v01)
        wp.atomic_add(iwe, w, y0 + 1, x0, v10)
        wp.atomic_add(iwe, w, y0 + 1, x0 + 1, v11)
        return
    # at the border: each vote that falls outside is dropped
    if y0 >= 0 and x0 >= 0:
        wp.atomic_add(iwe, w, y0, x0, v00)
    if y0 >= 0 and x0 + 1 < width:
        wp.atomic_add(iwe, w, y0, x0 + 1, v01)
    if y0 + 1 < height and x0 >= 0:
        wp.atomic_add(iwe, w, y0 + 1, x0, v10)
    if y0 + 1 < height and x0 + 1 < width:
        wp.atomic_add(iwe, w, y0 + 1, x0 + 1, v11)


@wp.func
def _event_param_grad(
    i: int,
    xs: wp.array(dtype=float),
    ys: wp.array(dtype=float),
    dts: wp.array(dtype=float),
    weights: wp.array(dtype=float),
    wids: wp.array(dtype=wp.int32),
    params: wp.array2d(dtype=float),
    model: int,
    height: int,
    width: int,
    rows: int,
    cols: int,
    grad_iwe: wp.array3d(dtype=float),
):
    # event i's gradient of the loss with respect to its window's params: (window, -1 for none; the 8
    # slots of _param_slots; the 8 values, 0 where a slot is repeated or unused)
    none = _vec8(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    w = int(wids[i])
    x = xs[i]
    y = ys[i]
    dt = dts[i]
    sl, fr = _param_slots(x, y, model, height, width, rows, cols)
    if w < 0 or w >= params.shape[0]:
        return -1, sl, none
    p = _gather_params(params, w, sl)
    q = _warp_point(x, y, dt, p, fr, model, height, width)
    if q[2] == 0.0:
        return -1, sl, none
    # dL/dx', dL/dy' through the bilinear weights of the four votes (outside pixels: no vote, no gradient)
    c = _bilinear_corner(q)
    x0 = int(c[0])
    y0 = int(c[1])
    g00 = float(0.0)
    g01 = float(0.0)
    g10 = float(0.0)
    g11 = float(0.0)
    if x0 >= 0 and x0 + 1 < width and y0 >= 0 and y0 + 1 < height:
        g00 = grad_iwe[w, y0, x0]
        g01 = grad_iwe[w, y0, x0 + 1]
        g10 = grad_iwe[w, y0 + 1, x0]
        g11 = grad_iwe[w, y0 + 1, x0 + 1]
    else:
        if y0 >= 0 and x0 >= 0:
            g00 = grad_iwe[w, y0, x0]
        if y0 >= 0 and x0 + 1 < width:
            g01 = grad_iwe[w, y0, x0 + 1]
        if y0 + 1 < height and x0 >= 0:
            g10 = grad_iwe[w, y0 + 1, x0]
        if y0 + 1 < height and x0 + 1 < width:
            g11 = grad_iwe[w, y0 + 1, x0 + 1]
    m = weights[i]
    gx = ((1.0 - c[3]) * (g01 - g00) + c[3] * (g11 - g10)) * m
    gy = ((1.0 - c[2]) * (g10 - g00) + c[2] * (g11 - g01)) * m
    if model == 1:
        h = _homography_terms(x, y, dt, p, height, width)
        u = h[0]
        v = h[1]
        s = -dt * h[5] / h[4]  # d(f a / c)/da times da/dh = -dt * (u, v, 1)
        ga = gx * s
        gb = gy * s
        # d(x')/dc = -f a / c^2, dc/dh6 = -dt u -> f a dt u / c^2 (likewise y', h7)
        gc = (gx * h[2] + gy * h[3]) * dt * h[5] / (h[4] * h[4])
        return w, sl, _vec8(ga * u, ga * v, ga, gb * u, gb * v, gb, gc * u, gc * v)
    if model == 3:
        # x' = x - dt * sum_n w_n vx_n: each of the four nodes gets -dt * w_n * (gx, gy)
        nw = _node_weights(fr)
        return (
            w,
            sl,
            _vec8(
                -dt * gx * nw[0],
                -dt * gy * nw[0],
                -dt * gx * nw[1],
                -dt * gy * nw[1],
                -dt * gx * nw[2],
                -dt * gy * nw[2],
                -dt * gx * nw[3],
                -dt * gy * nw[3],
            ),
        )
    return w, sl, _vec8(-dt * gx, -dt * gy, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


@wp.func
def _add_param_grad(grad_params: wp.array2d(dtype=float), w: int, sl: _vec8i, g: _vec8):
    for j in range(8):
        if g[j] != 0.0:
            wp.atomic_add(grad_params, w, sl[j], g[j])


@wp.kernel
def _backward_kernel(
    xs: wp.array(dtype=float),
    ys: wp.array(dtype=float),
    dts: wp.array(dtype=float),
    weights: wp.array(dtype=float),
    wids: wp.array(dtype=wp.int32),
    params: wp.array2d(dtype=float),
    model: int,
    height: int,
    width: int,
    rows: int,
    cols: int,
    per_thread: int,
    grad_iwe: wp.array3d(dtype=float),
    grad_params: wp.array2d(dtype=float),
):
    # thread t takes events [t * per_thread, (t + 1) * per_thread): consecutive events of one window
    # whose gradients land in the same slots (always for translation and homography) are summed in
    # registers and added once. With one add per event, every event of a window hit the same 8
    # entries, and atomic contention made the homography's backward slower than its torch reference on
    # a GPU; per_thread = 1 is that one-add-per-event form.
    t = wp.tid()
    n = xs.shape[0]
    a = t * per_thread
    b = wp.min(a + per_thread, n)
    run_w = int(-1)
    run_sl = _vec8i(0, 0, 0, 0, 0, 0, 0, 0)
    acc = _vec8(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    for i in range(a, b):
        w, sl, g = _event_param_grad(i, xs, ys, dts, weights, wids, params, model, height, width, rows, cols, grad_iwe)
        if w >= 0:
            same = w == run_w and (model <= 1 or (model == 2 and sl[0] == run_sl[0]))
            if not same:
                if run_w >= 0:
                    _add_param_grad(grad_params, run_w, run_sl, acc)
                run_w = w
                run_sl = sl
                acc = g
            else:
                acc = acc + g
    if run_w >= 0:
        _add_param_grad(grad_params, run_w, run_sl, acc)


@wp.kernel
def _backward_single_kernel(
    xs: wp.array(dtype=float),
    ys: wp.array(dtype=float),
    dts: wp.array(dtype=float),
    weights: wp.array(dtype=float),
    wids: wp.array(dtype=wp.int32),
    params: wp.array2d(dtype=float),
    model: int,
    height: int,
    width: int,
    rows: int,
    cols: int,
    per_thread: int,
    grad_iwe: wp.array3d(dtype=float),
    grad_params: wp.array2d(dtype=float),
):
    # _backward_kernel at per_thread = 1 without the run bookkeeping (grid_flow; patch_flow on CUDA),
    # where the run bookkeeping costs more than it saves: a kernel of its own (same arguments, as Warp
    # needs them spelled out) rather than a branch inside _backward_kernel, whose registers are sized
    # for the run loop (docs/BENCHMARKS.md, "Kernels").
    i = wp.tid()
    w, sl, g = _event_param_grad(i, xs, ys, dts, weights, wids, params, model, height, width, rows, cols, grad_iwe)
    if w >= 0:
        _add_param_grad(grad_params, w, sl, g)


def _launch(
    kernel,
    n: int,
    device: torch.device,
    arrays: list,
    scalars: list,
    outputs: list,
    chunks: list[tuple[int, int]] | None = None,
    per_thread: int = 1,
) -> None:
    """Launch ``kernel`` over the ``n`` events, ``per_thread`` consecutive events per thread; on the
    CPU, over each event range of ``chunks`` in its own thread (Warp's CPU backend runs a launch on
    one core; a launch releases the GIL)."""
    wo = [wp.from_torch(t.detach(), requires_grad=False) for t in outputs]
    wdev = wp.device_from_torch(device)
    if device.type == "cuda":
        wa = [wp.from_torch(t.detach(), requires_grad=False) for t in arrays]
        with wp.ScopedStream(wp.stream_from_torch(device)):
            wp.launch(kernel, dim=-(-n // per_thread), inputs=wa + scalars, outputs=wo, device=wdev)
        return
    chunks = chunks or [(0, n)]

    def run(a: int, b: int) -> None:
        # events are the leading arrays (per-event, sliced); params is per window (whole)
        wa = [wp.from_torch(t.detach()[a:b] if t.dim() == 1 else t.detach(), requires_grad=False) for t in arrays]
        wp.launch(kernel, dim=-(-(b - a) // per_thread), inputs=wa + scalars, outputs=wo, device=wdev)

    if kernel not in _loaded or len(chunks) == 1:  # the first launch loads the module: not concurrently
        run(*chunks[0])
        _loaded.add(kernel)
        chunks = chunks[1:]
    for f in [_pool(len(chunks)).submit(run, a, b) for a, b in chunks]:
        f.result()


def _run_length(model_id: int, device: torch.device) -> int:
    """Events per thread of the backward launch: runs of one window are summed before one atomic add
    where every event of a window writes the same entries (translation, homography; patch_flow on the
    CPU, where a thread is sequential anyway); grid_flow's events write scattered nodes: one each."""
    if model_id == 3 or (model_id == 2 and device.type == "cuda"):
        return 1
    return _RUN_LENGTH[device.type]


_RUN_LENGTH = {"cuda": 32, "cpu": 256}
_loaded: set = set()
_pools: dict[int, ThreadPoolExecutor] = {}
_MIN_CHUNK = 1 << 16  # events per CPU thread below which splitting a launch does not pay


def _pool(workers: int) -> ThreadPoolExecutor:
    if workers not in _pools:
        _pools[workers] = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="fastev-warp")
    return _pools[workers]


def _window_chunks(window_ids: Tensor) -> list[tuple[int, int]] | None:
    """CPU launch ranges [a, b) that never split a window (so no two threads write to one window's
    IWE or gradient row), about equal in size, one per torch CPU thread; None for one range.

    Needs ``window_ids`` [N] non-decreasing (every fastev caller sorts its events by window); an
    unsorted batch runs as one range.
    """
    n = window_ids.numel()
    threads = min(torch.get_num_threads(), n // _MIN_CHUNK)
    if window_ids.device.type != "cpu" or threads < 2 or bool((window_ids[1:] < window_ids[:-1]).any()):
        return None
    cuts = [0]
    for j in range(1, threads):
        target = j * n // threads
        w = window_ids[target : target + 1]
        lo = int(torch.searchsorted(window_ids, w, right=False))  # start of that window's run
        hi = int(torch.searchsorted(window_ids, w, right=True))  # its end
        cut = lo if target - lo <= hi - target else hi
        if cuts[-1] < cut < n:
            cuts.append(cut)
    cuts.append(n)
    return None if len(cuts) < 3 else list(zip(cuts[:-1], cuts[1:]))


class _WarpEvents(torch.autograd.Function):
    @staticmethod
    def forward(ctx, xs, ys, dts, weights, window_ids, params, model_id, height, width, rows, cols):
        iwe = torch.zeros((params.shape[0], height, width), dtype=torch.float32, device=params.device)
        ctx.chunks = _window_chunks(window_ids) if xs.numel() else None
        if xs.numel():
            _launch(
                _forward_kernel,
                xs.numel(),
                params.device,
                [xs, ys, dts, weights, window_ids, params],
                [model_id, height, width, rows, cols],
                [iwe],
                ctx.chunks,
            )
            testing.note_launch("warp_events.forward")
        ctx.save_for_backward(xs, ys, dts, weights, window_ids, params)
        ctx.consts = (model_id, height, width, rows, cols)
        return iwe

    @staticmethod
    @first_order_backward("warp_events")
    def backward(ctx, grad_iwe):
        xs, ys, dts, weights, window_ids, params = ctx.saved_tensors
        grad_params = torch.zeros_like(params)
        if xs.numel():
            per_thread = _run_length(ctx.consts[0], params.device)
            kernel = _backward_single_kernel if per_thread == 1 else _backward_kernel
            _launch(
                kernel,
                xs.numel(),
                params.device,
                [xs, ys, dts, weights, window_ids, params],
                [*ctx.consts, per_thread],
                [grad_iwe.to(torch.float32).contiguous(), grad_params],
                ctx.chunks,
                per_thread,
            )
            testing.note_launch("warp_events.backward")
        return None, None, None, None, None, grad_params, None, None, None, None, None


_MAX_SIDE = 1 << 20  # pixels (or patches, nodes) along an image side at most


def _check_inputs(
    xs, ys, dts, weights, window_ids, params, model, height, width, patch_grid, float_dtypes
) -> tuple[int, int]:
    if model not in MODELS:
        raise KernelInputError(f"model: expected one of {MODELS}, got {model!r}")
    check_int("height", height, 1, _MAX_SIDE)
    check_int("width", width, 1, _MAX_SIDE)
    if not (isinstance(patch_grid, (tuple, list)) and len(patch_grid) == 2):
        raise KernelInputError(f"patch_grid: expected (rows, cols), two integers >= 1, got {patch_grid!r}")
    rows, cols = (check_int(f"patch_grid[{i}]", v, 1, _MAX_SIDE) for i, v in enumerate(patch_grid))
    device = params.device if isinstance(params, torch.Tensor) else None
    check_tensor("params", params, dtype=float_dtypes, shape=(None, param_count(model, (rows, cols))))
    n = xs.shape[0] if isinstance(xs, torch.Tensor) and xs.dim() == 1 else None
    for name, t in (("xs", xs), ("ys", ys), ("dts", dts), ("weights", weights)):
        check_tensor(name, t, dtype=params.dtype, shape=(n,), device=device)
    check_tensor("window_ids", window_ids, dtype=torch.int32, shape=(n,), device=device)
    for name, t in (("xs", xs), ("ys", ys), ("dts", dts), ("weights", weights)):
        if t.requires_grad and torch.is_grad_enabled():
            raise KernelInputError(
                f"{name}: expected a tensor that does not require grad (the kernel gives gradients for "
                "params only; e.g. .detach())"
            )
    if n and params.shape[0] == 0:
        raise KernelInputError("params: expected at least one window when events are given")
    if n and value_checks_enabled():  # one host sync for both checks
        lo, hi = torch.aminmax(window_ids)
        lo, hi, bad = torch.stack([lo.long(), hi.long(), (~torch.isfinite(weights)).any().long()]).tolist()
        if lo < 0 or hi >= params.shape[0]:
            raise KernelInputError(f"window_ids: expected values in [0, {params.shape[0]}), got range [{lo}, {hi}]")
        if bad:
            raise KernelInputError("weights: expected finite vote weights, got NaN or infinity")
    return rows, cols


def warp_events(
    xs: Tensor,  # [N] float32 pixel column of each event
    ys: Tensor,  # [N] float32 pixel row
    dts: Tensor,  # [N] float32 time offset t_event - t_ref of its window (seconds, or any unit)
    weights: Tensor,  # [N] float32 vote weight (1, or polarity)
    window_ids: Tensor,  # [N] int32 window of each event, in [0, W)
    params: Tensor,  # [W, K] float32 motion parameters per window (K by model)
    *,
    model: str,
    height: int,
    width: int,
    patch_grid: tuple[int, int] = (1, 1),  # (rows, cols) of patches (patch_flow) or nodes (grid_flow)
) -> Tensor:  # [W, height, width] float32 image of warped events (IWE)
    """Warp events to their window's reference time and vote them bilinearly into one IWE per window.

    The models and their parameters are described in the module docstring; velocities are per
    unit of ``dts`` (pixels per second when ``dts`` is in seconds). An event whose warped position
    is not finite (NaN or infinite xs, ys, dts or params) votes nowhere, as one warped off the image;
    vote weights must be finite.

    Value checks (``fastev_kernels.value_checks``): a window id outside [0, W) or a non-finite weight
    raises :class:`KernelInputError`. With the checks off, an event of no window votes nowhere and
    adds nothing to the gradient (the kernels skip it; the result equals that without the event),
    and a non-finite weight is numeric only (NaN or inf votes in its window). Differentiable with respect to
    ``params`` only. Runs on the Warp device matching the tensors (cpu or cuda), all windows in one launch; with
    ``FASTEV_KERNELS_REFERENCE=1`` it runs the torch reference instead.

    Args:
        xs: [N] float32 pixel column of each event.
        ys: [N] float32 pixel row of each event.
        dts: [N] float32 time offset ``t_event - t_ref`` from its window's reference time (seconds, or
            any unit: the velocities are per that unit).
        weights: [N] float32 vote weight of each event (1, or its polarity), finite.
        window_ids: [N] int32 window of each event, in [0, W).
        params: [W, K] float32 motion parameters per window, K = :func:`param_count` of ``model``
            (layouts in the module docstring); the one input with a gradient.
        model: one of :data:`MODELS`.
        height: image rows, pixels.
        width: image columns, pixels.
        patch_grid: (rows, cols) of patches (patch_flow) or nodes (grid_flow); ignored by the others.

    Returns:
        [W, height, width] float32 image of warped events (IWE) per window: the sum of the bilinear votes.

    Raises:
        KernelInputError: for a wrong dtype, shape, device or layout, a ``params`` width that does not
            match ``model``, and (value checks on) the values above.

    >>> import torch
    >>> xs, ys = torch.tensor([2.0, 3.0]), torch.tensor([1.0, 1.0])
    >>> dts, ones = torch.tensor([0.0, 1.0]), torch.ones(2)
    >>> iwe = warp_events(xs, ys, dts, ones, torch.zeros(2, dtype=torch.int32),
    ...                   torch.tensor([[1.0, 0.0]]), model="translation", height=3, width=5)
    >>> iwe[0, 1].tolist()   # both events land on x = 2
    [0.0, 0.0, 2.0, 0.0, 0.0]
    """
    rows, cols = _check_inputs(
        xs, ys, dts, weights, window_ids, params, model, height, width, patch_grid, (torch.float32,)
    )
    if force_reference():
        return _warp_events_reference(
            xs, ys, dts, weights, window_ids, params, model=model, height=height, width=width, patch_grid=(rows, cols)
        )
    ensure_warp()
    return _WarpEvents.apply(
        xs, ys, dts, weights, window_ids, params, _MODEL_ID[model], int(height), int(width), rows, cols
    )


def _warp_events_reference(
    xs: Tensor,
    ys: Tensor,
    dts: Tensor,
    weights: Tensor,
    window_ids: Tensor,
    params: Tensor,
    *,
    model: str,
    height: int,
    width: int,
    patch_grid: tuple[int, int] = (1, 1),
) -> Tensor:
    """Pure-torch ``warp_events`` (same math, ``index_add_``), differentiable by autograd; any float dtype."""
    rows, cols = _check_inputs(
        xs, ys, dts, weights, window_ids, params, model, height, width, patch_grid, (torch.float32, torch.float64)
    )
    ok = (window_ids >= 0) & (window_ids < params.shape[0])  # the kernels skip events of no window
    wid = torch.where(ok, window_ids, 0).long()
    p = params[wid]  # [N, K]
    if model == "homography":
        f = float(max(width, height))
        cx, cy = width * 0.5, height * 0.5
        u = (xs - cx) / f
        v = (ys - cy) / f
        a = u - dts * (p[:, 0] * u + p[:, 1] * v + p[:, 2])
        b = v - dts * (p[:, 3] * u + p[:, 4] * v + p[:, 5])
        c = 1.0 - dts * (p[:, 6] * u + p[:, 7] * v)
        ok = ok & (c > _MIN_DEPTH)
        c = torch.where(ok, c, torch.ones_like(c))
        xw = cx + f * a / c
        yw = cy + f * b / c
    elif model == "grid_flow":
        vx, vy = _grid_velocity_reference(xs, ys, p, height, width, rows, cols)
        xw = xs - dts * vx
        yw = ys - dts * vy
    else:
        if model == "patch_flow":
            r = torch.clamp(torch.floor(ys * rows / height), 0, rows - 1).long()
            cc = torch.clamp(torch.floor(xs * cols / width), 0, cols - 1).long()
            k = 2 * (r * cols + cc)
        else:
            k = torch.zeros_like(wid)
        vx = p.gather(1, k[:, None])[:, 0]
        vy = p.gather(1, (k + 1)[:, None])[:, 0]
        xw = xs - dts * vx
        yw = ys - dts * vy
    ok = ok & (xw > -1.0) & (xw < width) & (yw > -1.0) & (yw < height)
    xw = torch.where(ok, xw, torch.zeros_like(xw))
    yw = torch.where(ok, yw, torch.zeros_like(yw))
    x0 = torch.floor(xw).detach()
    y0 = torch.floor(yw).detach()
    fx = xw - x0
    fy = yw - y0
    x0 = x0.long()
    y0 = y0.long()
    m = weights * ok.to(weights.dtype)
    flat = torch.zeros(params.shape[0] * height * width, dtype=params.dtype, device=params.device)
    for dy, dx, wt in ((0, 0, (1 - fx) * (1 - fy)), (0, 1, fx * (1 - fy)), (1, 0, (1 - fx) * fy), (1, 1, fx * fy)):
        xx = x0 + dx
        yy = y0 + dy
        keep = ok & (xx >= 0) & (xx < width) & (yy >= 0) & (yy < height)
        idx = (wid * height + yy.clamp(0, height - 1)) * width + xx.clamp(0, width - 1)
        flat = flat.index_add(0, idx, wt * m * keep.to(m.dtype))
    return flat.view(params.shape[0], height, width)


def grid_axis_stencil(
    x: Tensor,  # [...] coordinate along one image axis, pixels
    size: int,  # the image's extent along that axis, pixels
    n: int,  # grid_flow's nodes along that axis
) -> tuple[Tensor, Tensor, Tensor]:  # node i0, i1 [...] long, weight of i1 [...]
    """grid_flow's bilinear stencil along one axis (nodes spread over the image, positions outside
    clamped to its border); :func:`grid_node_weights` is its product over the two axes.

    Args:
        x: [...] coordinate of each point along one image axis, pixels (pixel centres at integers).
        size: the image's extent along that axis, pixels.
        n: grid_flow's nodes along that axis (1: a constant, every point on node 0).

    Returns:
        ``(i0, i1, w)``: the two nodes around each point, [...] long each (``i1 = i0 + 1``; both 0 when
        ``n`` is 1), and the weight of ``i1``, [...] in [0, 1] (that of ``i0`` is ``1 - w``), differentiable
        in ``x``.
    """
    if n == 1:
        zero = torch.zeros_like(x, dtype=torch.long)
        return zero, zero, torch.zeros_like(x)
    u = torch.clamp((x + 0.5) * (n - 1) / size, 0.0, n - 1.0)
    i0 = torch.clamp(torch.floor(u), max=n - 2).detach()
    return i0.long(), i0.long() + 1, u - i0


def grid_node_weights(
    xs: Tensor,  # [...] pixel column of each point
    ys: Tensor,  # [...] pixel row
    height: int,
    width: int,
    nodes: tuple[int, int],  # (rows, cols) of grid_flow's nodes
) -> tuple[Tensor, Tensor]:  # node index [..., 4] long (r * cols + c), weight [..., 4]
    """The four grid_flow nodes around each point and their bilinear weights (summing to 1): the
    stencil the Warp kernel uses, for callers that need the field's nodes (e.g. events per node).
    Positions outside the image are clamped to its border; differentiable in the weights.

    Args:
        xs: [...] pixel column of each point.
        ys: [...] pixel row of each point (the shape of ``xs``).
        height: image rows, pixels.
        width: image columns, pixels.
        nodes: (rows, cols) of grid_flow's nodes.

    Returns:
        ``(idx, w)``: node indices [..., 4] long (``r * cols + c``: top-left, top-right, bottom-left,
        bottom-right) and their weights [..., 4], summing to 1 over the last axis.

    >>> idx, w = grid_node_weights(torch.tensor([14.5]), torch.tensor([1.5]), 20, 30, (2, 2))
    >>> idx.tolist(), [round(v, 3) for v in w[0].tolist()]   # halfway across, a tenth of the way down
    ([[0, 1, 2, 3]], [0.45, 0.45, 0.05, 0.05])
    """
    rows, cols = (int(v) for v in nodes)
    c0, c1, fx = grid_axis_stencil(xs, width, cols)
    r0, r1, fy = grid_axis_stencil(ys, height, rows)
    idx = torch.stack([r0 * cols + c0, r0 * cols + c1, r1 * cols + c0, r1 * cols + c1], dim=-1)
    wts = torch.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], dim=-1)
    return idx, wts


def _grid_velocity_reference(
    xs: Tensor, ys: Tensor, p: Tensor, height: int, width: int, rows: int, cols: int
) -> tuple[Tensor, Tensor]:
    """Bilinear node velocities (vx [N], vy [N]) at the events' positions; p: [N, 2 rows cols] their window's nodes."""
    idx, wts = grid_node_weights(xs, ys, height, width, (rows, cols))
    return (wts * p.gather(1, 2 * idx)).sum(dim=1), (wts * p.gather(1, 2 * idx + 1)).sum(dim=1)


def _gaussian_1d(sigma: float, dtype: torch.dtype, device: torch.device) -> Tensor:
    r = max(1, int(math.ceil(3.0 * sigma)))
    k = torch.exp(-0.5 * (torch.arange(-r, r + 1, dtype=dtype, device=device) / sigma) ** 2)
    return k / k.sum()


@functools.lru_cache(maxsize=64)
def _gaussian_taps(sigma: float, dtype: torch.dtype) -> tuple[float, ...]:
    """``_gaussian_1d``'s taps as host numbers: the shifted sums read them on the host, so an IWE on a GPU
    costs no device sync per blur."""
    return tuple(_gaussian_1d(sigma, dtype, torch.device("cpu")).tolist())


def _blur_axis(img: Tensor, k: Tensor | tuple[float, ...], dim: int) -> Tensor:
    """Zero-padded 1-D convolution of ``img`` [W, H, Wd] along ``dim`` (1 or 2) by shifted sums.

    Faster than ``conv2d`` with a 1 x n kernel on single-channel images on the CPU, and as fast on a
    GPU (memory bound); it accumulates in place (no temporary per tap), and each tap adds
    only the overlap of the image and its shifted copy (no padded copy: that was a quarter of the
    blur's time on the CPU). ``k`` [n] holds the taps (n odd; a tensor or host numbers):
    ``out[j] = sum_i k[i] img[j + i - r]``, zero outside the image.
    """
    taps = k.tolist() if isinstance(k, Tensor) else list(k)
    r = (len(taps) - 1) // 2
    n = img.shape[dim]
    out = img * taps[r]
    for i, tap in enumerate(taps):
        o = i - r  # out[j] += tap * img[j + o] where 0 <= j + o < n
        if o == 0 or abs(o) >= n:
            continue
        if o > 0:
            out.narrow(dim, 0, n - o).add_(img.narrow(dim, o, n - o), alpha=tap)
        else:
            out.narrow(dim, -o, n + o).add_(img.narrow(dim, 0, n + o), alpha=tap)
    return out


def _smooth(img: Tensor, k: Tensor | tuple[float, ...] | None) -> Tensor:
    """The separable Gaussian of ``iwe_contrast`` on [W, H, Wd] (``k`` None: none)."""
    return img if k is None else _blur_axis(_blur_axis(img, k, 2), k, 1)


_CHUNK_PIXELS = 1 << 20  # CPU: the smoothed variance runs over this many pixels of windows at a time


def _pixel_chunks(iwe: Tensor) -> list[tuple[int, int]]:
    """Window ranges [a, b) of ``iwe`` [W, H, Wd] of about ``_CHUNK_PIXELS`` pixels each on the CPU (so
    that the blur's shifted sums stay in cache), all at once on a GPU (memory-bound either way; fewer
    launches)."""
    n = iwe.shape[0]
    if iwe.device.type != "cpu" or n == 0:
        return [(0, n)]
    step = max(1, _CHUNK_PIXELS // max(1, iwe.shape[1] * iwe.shape[2]))
    return [(a, min(n, a + step)) for a in range(0, n, step)]


def _joined(parts: list[Tensor]) -> Tensor:
    """The chunks' results in window order (no copy for a single chunk)."""
    return parts[0] if len(parts) == 1 else torch.cat(parts)


class _SmoothedVariance(torch.autograd.Function):
    """Variance of the smoothed IWE with a hand-written backward: the zero-padded blur with symmetric
    taps is its own adjoint, so d var / d iwe = blur(2 m (blur(iwe) - mean) / total): two blurs and
    one saved image instead of autograd's graph through every shifted sum. Windows are independent:
    both passes run over chunks of them (``_pixel_chunks``)."""

    @staticmethod
    def forward(ctx, iwe, k, mask):
        outs, saved = [], []
        for a, b in _pixel_chunks(iwe):
            img = _smooth(iwe[a:b], k)
            if mask is None:
                mean = img.mean(dim=(1, 2), keepdim=True)
                centred = img - mean
                outs.append(centred.pow(2).mean(dim=(1, 2)))
                saved.append(centred.mul_(1.0 / (img.shape[1] * img.shape[2])))
            else:
                m = (mask if mask.dim() == 2 else mask[a:b]).to(img.dtype).expand_as(img)
                total = m.sum(dim=(1, 2), keepdim=True).clamp_min(1e-12)
                mean = (img * m).sum(dim=(1, 2), keepdim=True) / total
                centred = (img - mean) * m
                outs.append((centred * (img - mean)).sum(dim=(1, 2)) / total[:, 0, 0])
                saved.append(centred.div_(total))
        ctx.save_for_backward(_joined(saved))
        ctx.k = k
        return _joined(outs)

    @staticmethod
    @first_order_backward("iwe_contrast")
    def backward(ctx, grad_out):
        (centred,) = ctx.saved_tensors
        scale = 2.0 * grad_out
        return (
            _joined([_smooth(centred[a:b] * scale[a:b, None, None], ctx.k) for a, b in _pixel_chunks(centred)]),
            None,
            None,
        )


def _check_contrast_inputs(iwe, sigma, mask) -> None:
    if not isinstance(iwe, torch.Tensor) or iwe.dim() != 3:
        raise KernelInputError(f"iwe: expected a [W, H, Wd] tensor, got {getattr(iwe, 'shape', type(iwe))}")
    if isinstance(sigma, bool) or not isinstance(sigma, (int, float)) or not 0 <= sigma <= 1e3:
        raise KernelInputError(f"sigma: expected a number of pixels in [0, 1000], got {sigma!r}")
    if iwe.shape[1] == 0 or iwe.shape[2] == 0:
        raise KernelInputError(f"iwe: expected images of at least one pixel, got {list(iwe.shape)}")
    if mask is not None:
        if not isinstance(mask, torch.Tensor) or (mask.shape != iwe.shape[1:] and mask.shape != iwe.shape):
            raise KernelInputError(
                f"mask: expected a tensor of shape {list(iwe.shape[1:])} or {list(iwe.shape)}, "
                f"got {getattr(mask, 'shape', type(mask).__name__)}"
            )
        if mask.dtype != torch.bool and value_checks_enabled() and bool((mask < 0).any()):
            raise KernelInputError("mask: expected weights >= 0 (or a bool mask)")


def iwe_contrast(
    iwe: Tensor,  # [W, H, Wd] image of warped events per window
    sigma: float = 1.0,  # Gaussian smoothing in pixels (0: none)
    mask: Tensor | None = None,  # [H, Wd] or [W, H, Wd] pixels to use (bool or weights)
) -> Tensor:  # [W] variance of the smoothed IWE over the (masked) pixels
    """Contrast of each IWE: the variance of its Gaussian-smoothed image (torch, differentiable in ``iwe``).

    The smoothing is a separable Gaussian (radius ceil(3 sigma), normalised taps) with zero
    padding, so the gradient of the variance flows back through ``warp_events`` to the motion
    parameters. The backward is hand-written (``_iwe_contrast_reference`` is the autograd one);
    no gradient flows into ``mask``. Negative mask weights raise :class:`KernelInputError` unless the
    value checks are off (``fastev_kernels.value_checks``); then they are numeric only.

    Args:
        iwe: [W, H, Wd] image of warped events per window (:func:`warp_events`'s output), float.
        sigma: standard deviation of the Gaussian smoothing, pixels, in [0, 1000] (0: none).
        mask: the pixels to use: [H, Wd] (every window) or [W, H, Wd], bool or weights >= 0; None: all.

    Returns:
        [W] variance of each smoothed IWE over the (masked, weighted) pixels, in squared vote units.

    >>> import torch
    >>> sharp = torch.zeros(1, 9, 9); sharp[0, 4, 4] = 4.0
    >>> blurred = torch.zeros(1, 9, 9); blurred[0, 4, 3:7] = 1.0
    >>> bool(iwe_contrast(sharp) > iwe_contrast(blurred))
    True
    """
    _check_contrast_inputs(iwe, sigma, mask)
    if force_reference():
        return _iwe_contrast_reference(iwe, sigma, mask)
    k = _gaussian_taps(float(sigma), iwe.dtype) if sigma > 0 else None
    return _SmoothedVariance.apply(iwe, k, None if mask is None else mask.detach())


def _iwe_contrast_reference(iwe: Tensor, sigma: float = 1.0, mask: Tensor | None = None) -> Tensor:
    """``iwe_contrast`` by plain autograd (the same math)."""
    _check_contrast_inputs(iwe, sigma, mask)
    img = _smooth(iwe, _gaussian_taps(float(sigma), iwe.dtype) if sigma > 0 else None)
    if mask is None:
        return img.var(dim=(1, 2), unbiased=False)
    m = mask.to(img.dtype).expand_as(img)
    total = m.sum(dim=(1, 2)).clamp_min(1e-12)
    mean = (img * m).sum(dim=(1, 2)) / total
    return (((img - mean[:, None, None]) ** 2) * m).sum(dim=(1, 2)) / total
