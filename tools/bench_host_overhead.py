"""Host overhead per call of the ops of a training step, on tiny tensors (the kernels' own work negligible).

    python tools/bench_host_overhead.py [--repeat N] [--rounds N] [--checks] [--ops] [--json PATH]

Prints, per op, the median microseconds of a forward call and of a forward + backward, the part of it
spent inside Taichi's C++ ``launch_kernel`` (on the CPU that runs the kernel itself, so the rest is the
host overhead that a GPU step pays), and the aten ops each dispatches (a TorchDispatchMode counter).
``--checks`` keeps the value checks on (default: off, as a training step runs between checked steps).
Run on the CPU: host time is the same Python as on a GPU.
"""

import argparse
import collections
import contextlib
import gc
import json
import statistics
import time

import torch
from torch.utils._python_dispatch import TorchDispatchMode

from fastev_kernels import taichi_launch, value_checks
from fastev_kernels.compositing import composite
from fastev_kernels.hash_encoding import hash_encode
from fastev_kernels.marching import march_rays
from fastev_kernels.occupancy import OccupancyGrid
from fastev_kernels.patch_grad import patch_gradient


class _OpCounter(TorchDispatchMode):
    def __init__(self):
        super().__init__()
        self.ops = collections.Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.ops[str(func.overloadpacket.__name__)] += 1
        return func(*args, **(kwargs or {}))


class _TimedProgram:
    """A plan's Taichi program whose ``launch_kernel`` adds its time to ``spent`` (ns); the rest delegates."""

    spent = 0

    def __init__(self, program):
        self._program = program

    def __getattr__(self, name):
        return getattr(self._program, name)

    def launch_kernel(self, *args):
        start = time.perf_counter_ns()
        self._program.launch_kernel(*args)
        _TimedProgram.spent += time.perf_counter_ns() - start


def _time_launches():
    """Wrap the program of every launch plan made so far (after a warm-up, so every plan exists)."""
    for planned in [o for o in gc.get_objects() if type(o) is taichi_launch._Planned]:
        for plan in planned.plans.values():
            if not isinstance(plan.program, _TimedProgram):
                plan.program = _TimedProgram(plan.program)


def _untime_launches():
    """Give every launch plan its own program back (the wrappers are this tool's, not the process's)."""
    for planned in [o for o in gc.get_objects() if type(o) is taichi_launch._Planned]:
        for plan in planned.plans.values():
            if isinstance(plan.program, _TimedProgram):
                plan.program = plan.program._program


def _cases():
    """name -> (forward() returning the outputs to differentiate, grads for them or None: forward only)."""
    g = torch.Generator().manual_seed(0)
    # compositing: 64 rays x 4 samples, 3 channels; colour, depth and opacity receive gradients
    n_rays, per = 64, 4
    sigmas = torch.rand(n_rays * per, generator=g).requires_grad_()
    values = torch.rand(n_rays * per, 3, generator=g).requires_grad_()
    t0 = torch.rand(n_rays * per, generator=g)
    t1 = t0 + 0.01
    info = torch.stack((torch.arange(n_rays) * per, torch.full((n_rays,), per)), dim=1).to(torch.int32)
    comp_grads = (torch.ones(n_rays, 3), torch.ones(n_rays), torch.ones(n_rays))

    def comp():
        c, d, o, _ = composite(sigmas, values, t0, t1, info)
        return c, d, o

    # patch gradient: 8 patches of 4x4, one channel; both outputs receive gradients
    patches = torch.rand(8, 4, 4, 1, generator=g).requires_grad_()
    pg_grads = (torch.ones(8, 4, 4, 1), torch.ones(8, 4, 4, 1))

    # hash encoding: 256 points, 8 levels x 2 features, 2**12 rows; the table receives the gradient
    table = (torch.rand(8, 2**12, 2, generator=g) * 1e-2).requires_grad_()
    res = torch.tensor([16, 24, 36, 54, 81, 122, 183, 275], dtype=torch.int32)
    pos = torch.rand(256, 3, generator=g)
    he_grads = (torch.ones(256, 16),)

    # marching: 64 rays through a 32^3 grid (no gradient)
    grid = OccupancyGrid([-1, -1, -1, 1, 1, 1], resolution=32)
    rays_o = torch.tensor([[0.0, 0.0, -3.0]]).repeat(64, 1)
    rays_d = torch.nn.functional.normalize(torch.randn(64, 3, generator=g) * 0.1 + torch.tensor([0.0, 0.0, 1.0]), dim=1)
    jitter = torch.rand(64, generator=g)

    def march():
        with torch.no_grad():
            return march_rays(
                rays_o, rays_d, grid, near=0.1, far=6.0, step_size=0.5, max_samples_per_ray=8, jitter=jitter
            )

    return {
        "composite": (comp, comp_grads),
        "patch_gradient": (lambda: patch_gradient(patches), pg_grads),
        "hash_encode": (lambda: (hash_encode(pos, table, res),), he_grads),
        "march_rays": (march, None),
    }


def _time(fn, repeat: int) -> tuple[float, float]:
    """(median us per call, median us of it inside launch_kernel)."""
    for _ in range(20):
        fn()
    _time_launches()
    times, launches = [], []
    for _ in range(repeat):
        _TimedProgram.spent = 0
        start = time.perf_counter_ns()
        fn()
        times.append(time.perf_counter_ns() - start)
        launches.append(_TimedProgram.spent)
    return statistics.median(times) / 1e3, statistics.median(launches) / 1e3


def _ops(fn) -> int:
    with _OpCounter() as counter:
        fn()
    return sum(counter.ops.values()), dict(counter.ops)


@contextlib.contextmanager
def _launches_restored():
    try:
        yield
    finally:
        _untime_launches()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=2000)
    parser.add_argument("--rounds", type=int, default=3, help="rounds of all ops; the lowest median is kept")
    parser.add_argument("--checks", action="store_true", help="value checks on")
    parser.add_argument("--json", help="write the figures here")
    parser.add_argument("--ops", action="store_true", help="print each case's aten ops")
    args = parser.parse_args(argv)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # one thread: the host's own work, not the kernels' spread over cores
    results = {}
    with value_checks(args.checks), _launches_restored():
        for name, (forward, grads) in _cases().items():
            cases = {"forward": forward}
            if grads is not None:
                cases["forward+backward"] = lambda f=forward, g=grads: torch.autograd.backward(f(), g)
            for kind, fn in cases.items():
                us, launch = min(_time(fn, args.repeat) for _ in range(args.rounds))
                n_ops, ops = _ops(fn)
                host = us - launch
                results[f"{name} {kind}"] = {"us": round(us, 1), "host_us": round(host, 1), "aten_ops": n_ops}
                print(
                    f"{name:16s} {kind:17s} {us:8.1f} us  (launch_kernel {launch:6.1f}, rest {host:6.1f})"
                    f"  {n_ops:3d} aten ops"
                )
                if args.ops:
                    print("    ", ops)
    torch.set_num_threads(threads)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
