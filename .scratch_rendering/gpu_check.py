import sys, time, importlib.util, torch
sys.path.insert(0, ".scratch_rendering")
from fastev_kernels.occupancy import OccupancyGrid
from fastev_kernels.marching import march_rays, _march_rays_reference
from fastev_kernels.compositing import composite, _composite_reference
import march_nodda
dev = "cuda"
# marching exactness on cuda
bad = tot = rays = 0
for seed in range(20):
    torch.manual_seed(seed)
    C = [1,2,3][seed%3]; Rr = [8,16,32][seed%3]
    g = OccupancyGrid([-1,-0.5,-1,1,1.5,0.5], resolution=Rr, n_cascades=C).to(dev)
    g.density.copy_((torch.rand_like(g.density) < 0.3).float()); g._rebuild()
    R=2000
    o = torch.randn(R,3, device=dev); o = o/o.norm(dim=1,keepdim=True)*(3 if seed%2 else 0.5)
    d = torch.randn(R,3, device=dev); d = d/d.norm(dim=1,keepdim=True)
    j = torch.rand(R, device=dev)
    cone = 0.0 if seed % 4 < 2 else 0.02
    kw = dict(near=0.05,far=20,step_size=0.013,jitter=j, cone_angle=cone, max_samples_per_ray=300)
    a = march_rays(o,d,g,**kw); b = _march_rays_reference(o,d,g,**kw)
    tot += b.t_starts.numel(); rays += R
    bad += (a.packed_info[:,1] != b.packed_info[:,1]).sum().item()
print(f"cuda march: {bad} rays differ of {rays} ({tot} samples)")
# compositing on cuda
torch.manual_seed(0)
R, P = 4096, 64
n = R*P
info = torch.stack((torch.arange(R)*P, torch.full((R,), P)), 1).int().to(dev)
ts = (1 + 0.01*torch.arange(P)).repeat(R).to(dev); te = ts + 0.01
s = (50*torch.rand(n, device=dev)).requires_grad_(); v = torch.rand(n, 3, device=dev).requires_grad_()
gc = torch.randn(R, 3, device=dev)
outs = []
for fn in (composite, _composite_reference):
    c, dd, op, w = fn(s, v, ts, te, info)
    loss = (c*gc).sum() + dd.sum() + op.sum() + (w**2).sum()
    outs.append((c, dd, op, w) + torch.autograd.grad(loss, (s, v)))
for x, y in zip(*outs):
    print("composite max abs diff", (x-y).abs().max().item())
# DDA vs none on cuda, bench grid
spec = importlib.util.spec_from_file_location("rendering", "tools/bench/rendering.py")
m = importlib.util.module_from_spec(spec); spec.loader.exec_module(m)
g = OccupancyGrid([-1,-1,-1,1,1,1], resolution=128).to(dev); g.update(0, m._shell_density, m._STEP)
o, d = m._camera_rays(4096, 16, dev, torch.Generator().manual_seed(0))
for name, f in [("dda", march_rays), ("nodda", march_nodda.march_rays)]:
    for _ in range(3): s_ = f(o, d, g, near=0.05, far=10, step_size=m._STEP)
    torch.cuda.synchronize(); ts_=[]
    for _ in range(20):
        t=time.perf_counter(); s_ = f(o, d, g, near=0.05, far=10, step_size=m._STEP); torch.cuda.synchronize(); ts_.append(time.perf_counter()-t)
    print(name, s_.t_starts.numel(), round(sorted(ts_)[10]*1e3, 3), "ms")
