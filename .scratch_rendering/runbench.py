import sys, time, importlib.util, torch
spec = importlib.util.spec_from_file_location("rendering", "tools/bench/rendering.py")
m = importlib.util.module_from_spec(spec); spec.loader.exec_module(m)
dev = sys.argv[1]; quick = sys.argv[2] == "1"
t = time.time(); cases = m.bench_cases(dev, quick); print("build", time.time() - t)
def timeit(f, n=21):
    f(); 
    if dev == "cuda": torch.cuda.synchronize()
    ts = []
    for _ in range(n):
        t = time.perf_counter(); f()
        if dev == "cuda": torch.cuda.synchronize()
        ts.append(time.perf_counter() - t)
    ts.sort(); return ts[len(ts)//2]
for c in cases:
    r = {k: timeit(c[k]) * 1e3 for k in ("kernel_fwd", "kernel_fwdbwd", "ref_fwd", "ref_fwdbwd")}
    print(f"{c['op']:32s} {c['size']:40s} items={c['items']:8d} " + " ".join(f"{k}={v:8.3f}ms" for k, v in r.items()))
