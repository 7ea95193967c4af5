"""`--preset mlp` against EventNeRF's released training code, written out by hand here in plain torch:
its loss on a fixed batch (event loss on log(I^2.2 + eps) differences at both levels + 1e-4 x the end
rays' distortion loss at both levels), its per-ray bounds (from 1e-4 to where the ray leaves the scene's
sphere), the start ray rendered at the end ray's depths, its windows and draws; and every new setting
refused by name when it is bad."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from conftest import TINY_TRAIN
from error_support import input_error
from fastev.config import load_config, load_settings

SMALL_MLP = [
    "train.mlp.width=16",
    "train.mlp.depth=3",
    "train.mlp.skip=2",
    "train.mlp.coarse_samples=8",
    "train.mlp.fine_samples=8",
]
TINY = 1e-6  # EventNeRF's TINY_NUMBER


# ------------------------------------------------------------------ EventNeRF's formulas, by hand
def official_intersect_sphere(o, d):
    """Depth (in units of |d|) where the ray leaves the unit sphere."""
    d1 = -(d * o).sum(-1) / (d * d).sum(-1)
    p = o + d1[:, None] * d
    return d1 + torch.sqrt(1.0 - (p * p).sum(-1)) / d.norm(dim=-1)


def official_coarse(near, far, n):
    step = (far - near) / (n - 1)
    z = torch.stack([near + i * step for i in range(n)], dim=-1)
    mids = 0.5 * (z[:, 1:] + z[:, :-1])
    upper, lower = torch.cat([mids, z[:, -1:]], -1), torch.cat([z[:, :1], mids], -1)
    return lower + (upper - lower) * torch.rand_like(z)


def official_sample_pdf(bins, weights, n):
    weights = weights + TINY
    pdf = weights / weights.sum(-1, keepdim=True)
    cdf = torch.cat([torch.zeros_like(pdf[:, :1]), torch.cumsum(pdf, -1)], -1)
    M = weights.shape[-1]
    u = torch.rand(weights.shape[0], n)
    above = (u[..., None] >= cdf[:, None, :M]).sum(-1)
    below = (above - 1).clamp(min=0)
    idx = torch.stack([below, above], -1)
    cdf_g = torch.gather(cdf[:, None].expand(-1, n, -1), -1, idx)
    bins_g = torch.gather(bins[:, None].expand(-1, n, -1), -1, idx)
    denom = cdf_g[..., 1] - cdf_g[..., 0]
    denom = torch.where(denom < TINY, torch.ones_like(denom), denom)
    return bins_g[..., 0] + (u - cdf_g[..., 0]) / denom * (bins_g[..., 1] - bins_g[..., 0] + TINY)


def official_render(net, o, d, z_max, z, bg):
    """NerfNet.forward (no background network): colour, weights, ldist; o, d, z in the sphere's frame."""
    N = z.shape[-1]
    pts = o[:, None] + z[..., None] * d[:, None]
    sigma, rgb = net(pts.reshape(-1, 3), (d / d.norm(dim=-1, keepdim=True))[:, None].expand(-1, N, -1).reshape(-1, 3))
    sigma, rgb = sigma.reshape(-1, N), rgb.reshape(-1, N, rgb.shape[-1])
    dnorm = d.norm(dim=-1, keepdim=True)
    dists = dnorm * torch.cat([z[:, 1:] - z[:, :-1], z_max[:, None] - z[:, -1:]], -1)
    alpha = 1 - torch.exp(-sigma * dists)
    T = torch.cumprod(1 - alpha + TINY, -1)
    bg_lambda = T[:, -1]
    w = alpha * torch.cat([torch.ones_like(T[:, :1]), T[:, :-1]], -1)
    rgb_map = (w[..., None] * rgb).sum(-2) + bg_lambda[:, None] * bg
    mid = dnorm * torch.cat([(z[:, 1:] + z[:, :-1]) / 2, (z_max[:, None] + z[:, -1:]) / 2], -1)
    ldist = (w[..., None] * w[:, None] * (mid[..., None] - mid[:, None]).abs()).sum((-2, -1)) + (
        1 / 3 * w**2 * dists
    ).sum(-1)
    return rgb_map, w, ldist


def _official_losses(field, bg, start, end, target, eps):
    """EventNeRF's per-level losses summed: (event loss, mean ldist of the end rays), coarse + fine."""
    (o0, d0), (o1, d1) = start, end
    R = o1.shape[0]
    far = official_intersect_sphere(o1, d1)
    z = official_coarse(torch.full((R,), 1e-4), far, 8)
    col0_c, _, _ = official_render(field.coarse, o0, d0, far, z, bg)  # the start ray at the end ray's depths
    col1_c, w_c, ld_c = official_render(field.coarse, o1, d1, far, z, bg)
    z_f = official_sample_pdf(0.5 * (z[:, 1:] + z[:, :-1]), w_c[:, 1:-1], 8)
    z_all, _ = torch.sort(torch.cat([z, z_f], -1), -1)
    col0_f, _, _ = official_render(field.fine, o0, d0, far, z_all, bg)
    col1_f, _, ld_f = official_render(field.fine, o1, d1, far, z_all, bg)

    def event(c1, c0):
        diff = torch.log(c1[:, 0] ** 2.2 + eps) - torch.log(c0[:, 0] ** 2.2 + eps)
        return ((diff - target) ** 2).mean()

    return event(col1_c, col0_c) + event(col1_f, col0_f), ld_c.mean() + ld_f.mean()


def _trainer(scene, tmp_path, *over):
    from fastev.train.trainer import Trainer

    cfg = load_config(["mlp"], [*TINY_TRAIN, *SMALL_MLP, *over])
    return Trainer(scene, cfg, tmp_path / "run", progress=False)


def test_the_presets_loss_on_a_fixed_batch_is_eventnerfs(tiny_scene, tmp_path):
    from fastev.sampling import PixelBatch

    tr = _trainer(tiny_scene, tmp_path)
    d = tr.data
    R = 6
    batch = PixelBatch(
        window=torch.tensor([3, 3, 3, 10, 10, 10]),
        y=torch.tensor([4, 12, 12, 20, 7, 11]),
        x=torch.tensor([5, 16, 17, 30, 2, 14]),
        target=torch.tensor([1.0, -2, 0, 3, 0, -1]),
        patch_size=0,
    )
    torch.manual_seed(123)
    got = tr.compute_losses(batch, step=0)

    # by hand: the scene's sphere (NeRF++'s normalisation: mean camera centre, 1.1 x the farthest camera or
    # box corner), the rays moved into its frame, EventNeRF's sampling, rendering and loss
    centres = tr.scene.require_poses().centres
    corners = np.array(
        [
            [x, y, z]
            for x in tr.scene.meta.aabb[0::3]
            for y in tr.scene.meta.aabb[1::3]
            for z in tr.scene.meta.aabb[2::3]
        ]
    )
    mid = centres.mean(0)
    radius = 1.1 * max(np.linalg.norm(centres - mid, axis=1).max(), np.linalg.norm(corners - mid, axis=1).max())
    mid = torch.tensor(mid, dtype=torch.float32)
    dirs = d.dirs_cam[batch.y, batch.x]

    def rays(frames):
        pose = d.poses[frames[batch.window]]
        world_d = torch.einsum("rij,rj->ri", pose[:, :3, :3], dirs)
        return (pose[:, :3, 3] - mid) / radius, torch.nn.functional.normalize(world_d, dim=-1)

    (o0, d0), (o1, d1) = rays(d.start_frames), rays(d.end_frames)
    torch.manual_seed(123)
    torch.rand(2 * R)  # the trainer's jitter draw comes first (it only says "training")
    with torch.no_grad():
        event_hand, ldist_hand = _official_losses(
            tr.model.field, tr.tcfg.event.background, (o0, d0), (o1, d1), batch.target * tr.C, tr.log_eps
        )
    assert tr.gamma == pytest.approx(2.2)
    total_hand = event_hand + 1e-4 * ldist_hand
    got = {k: float(v.detach()) for k, v in got.items()}
    assert got["event"] == pytest.approx(float(event_hand), rel=1e-5)
    assert got["ldist"] == pytest.approx(float(ldist_hand), rel=1e-4)
    assert got["total"] == pytest.approx(float(total_hand), rel=1e-5)
    # the distortion term is in the total at 1e-4 (the trainer's sum of its weighted terms, in float32)
    assert float(ldist_hand) > 1e-2
    assert got["total"] - got["event"] == pytest.approx(1e-4 * float(ldist_hand), rel=1e-2)


def _renderer(*over, sphere=None, channels=1):
    from fastev.field import make_field
    from fastev.rendering import Renderer

    tcfg = load_settings(["mlp"], [*SMALL_MLP, *over]).train
    field = make_field("mlp", [-1, -1, -1, 1, 1, 1], channels, tcfg)
    return Renderer(field, tcfg, near=0.5, far=9.0, background=0.6, sphere=sphere)


def test_per_ray_bounds_are_the_spheres():
    # a sphere of radius 2 about (1, 2, 3); a ray from 0.5 m off its centre straight along +y leaves it at
    # sqrt(2^2 - 0.5^2) = 1.9365 m, one along the offset at 1.5 m; near is 1e-4 sphere radii
    r = _renderer(sphere=((1.0, 2.0, 3.0), 2.0))
    o = torch.tensor([[1.5, 2.0, 3.0], [1.5, 2.0, 3.0], [1.0, 2.0, 3.0]])
    d = torch.tensor([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.6, 0.0, 0.8]])
    near, far = r.ray_bounds(o, d)
    np.testing.assert_allclose(far.numpy(), [np.sqrt(4 - 0.25), 1.5, 2.0], rtol=1e-6)
    np.testing.assert_allclose(near.numpy(), 2e-4, rtol=1e-6)
    # EventNeRF's intersect_sphere in its unit sphere, with a non-unit direction (its rays are K^-1 (u, v, 1)):
    # a depth in units of |d|, the same point
    dd = d * torch.tensor([[2.0], [0.5], [1.3]])
    np.testing.assert_allclose(
        (official_intersect_sphere((o - torch.tensor([1.0, 2.0, 3.0])) / 2, dd) * dd.norm(dim=-1) * 2).numpy(),
        far.numpy(),
        rtol=1e-6,
    )
    # rendered unjittered, the coarse points run from near to the exit (EventNeRF's linspace)
    seen = []
    real = r.field.query
    r.field.query = lambda net, p, dirs: seen.append(p.detach().clone()) or real(net, p, dirs)
    r(o[:1], d[:1], jitter=None)
    t = ((seen[0] - o[0]) @ d[0]).numpy()
    np.testing.assert_allclose(t, np.linspace(2e-4, np.sqrt(3.75), 8), rtol=1e-5, atol=1e-6)
    # box bounds: fastev's global near and far
    box = _renderer("train.mlp.ray_bounds=box", "train.mlp.frame=world")
    near, far = box.ray_bounds(o, d)
    assert near.tolist() == [0.5] * 3 and far.tolist() == [9.0] * 3


def _recorded_depths(r, o, d):
    """Each render call's sample depths along the rays, [R, S] per network pass."""
    seen = []
    real = r.field.query

    def record(net, p, dirs):
        seen.append(p.detach().reshape(o.shape[0], -1, 3))
        return real(net, p, dirs)

    r.field.query = record
    torch.manual_seed(0)
    r(o, d, jitter=torch.rand(o.shape[0]), pairs=True)
    return [((p - o[:, None]) * d[:, None]).sum(-1) for p in seen]


def test_the_start_ray_takes_the_end_rays_depths_and_far_bound():
    g = torch.Generator().manual_seed(1)
    o = torch.randn(8, 3, generator=g) * 0.5
    d = torch.nn.functional.normalize(torch.randn(8, 3, generator=g), dim=-1)
    o[4:] += 0.3  # the end poses: other origins, so their spheres' exits differ from the start rays'
    shared = _recorded_depths(_renderer(sphere=((0.0, 0.0, 0.0), 3.0)), o, d)
    assert len(shared) == 2
    for z in shared:  # coarse, fine: the start rays (first half) at the end rays' depths (read back from positions)
        torch.testing.assert_close(z[:4], z[4:], rtol=0, atol=1e-5)
    own = _recorded_depths(_renderer("train.mlp.shared_start_samples=false", sphere=((0.0, 0.0, 0.0), 3.0)), o, d)
    assert all(float((z[:4] - z[4:]).abs().max()) > 0.05 for z in own)
    # and their last interval ends at the end rays' far bound: in a constant fog a start ray is exactly as
    # opaque as its end ray (its own exit lies elsewhere)
    for share, same in ((True, True), (False, False)):
        r = _renderer(f"train.mlp.shared_start_samples={str(share).lower()}", sphere=((0.0, 0.0, 0.0), 3.0))
        for net in (r.field.coarse, r.field.fine):
            net.forward = lambda p, dirs: (torch.full((p.shape[0],), 0.5), torch.full((p.shape[0], 1), 0.2))
        torch.manual_seed(0)
        out = r(o, d, jitter=torch.rand(8), pairs=True)
        assert torch.allclose(out["opacity"][:4], out["opacity"][4:], rtol=1e-6) == same


def test_distortion_loss_is_mip_nerf_360s_double_sum():
    from fastev.losses import distortion_loss

    g = torch.Generator().manual_seed(0)
    w = torch.rand(5, 40, generator=g) / 40
    edges = torch.sort(torch.rand(5, 41, generator=g) * 3, dim=-1).values
    m, dl = 0.5 * (edges[:, 1:] + edges[:, :-1]), edges[:, 1:] - edges[:, :-1]
    hand = (w[:, :, None] * w[:, None] * (m[:, :, None] - m[:, None]).abs()).sum((1, 2)) + (w**2 * dl).sum(1) / 3
    np.testing.assert_allclose(distortion_loss(w, edges).numpy(), hand.numpy(), rtol=1e-5)
    # one sample holding all the weight: only its own interval's third; two far apart: their distance counts
    e = torch.tensor([[0.0, 1.0, 2.0, 5.0]])
    assert float(distortion_loss(torch.tensor([[0.0, 1.0, 0.0]]), e)) == pytest.approx(1 / 3)
    two = 2 * 0.25 * 3.0 + (0.25 + 0.75) / 3  # the pair (both orders) 3 m apart + each one's own third
    assert float(distortion_loss(torch.tensor([[0.5, 0.0, 0.5]]), e)) == pytest.approx(two)


def test_distortion_weighs_three_times_on_colour_scenes():
    from fastev.losses import ldist_balance

    assert ldist_balance(1) == 1.0 and ldist_balance(3) == 3.0


def test_eventnerfs_end_views_start_after_the_longest_window():
    from fastev.priors.windows import make_windows

    times = np.linspace(0, 1, 12)
    every = make_windows(times, max_frames=3, seed=4)
    late = make_windows(times, max_frames=3, seed=4, end_frames="after_max")
    assert every.end_frames.tolist() == list(range(1, 12)) and late.end_frames.tolist() == list(range(4, 12))
    assert late.start_frames.min() >= 1  # no window clipped at frame 0
    np.testing.assert_array_equal(late.start_frames, every.start_frames[3:])  # a frame's window either way
    with input_error("train.window.end_frames"):
        make_windows(times[:4], max_frames=3, end_frames="after_max")


def test_eventnerf_pixels_without_replacement():
    from fastev.sampling import PixelSampler

    ev = torch.zeros(10, 10, dtype=torch.int16)
    ev[2, :6] = 1  # 6 event pixels
    over = ["strategy=eventnerf_pixels", "with_replacement=false", "event_fraction=0.5"]
    cfg = load_settings(["event_only"], [f"train.sampling.{o}" for o in over]).train.sampling
    s = PixelSampler(
        torch.stack([torch.zeros_like(ev), ev]),
        torch.tensor([0]),
        torch.tensor([1]),
        cfg,
        torch.Generator().manual_seed(0),
    )
    for _ in range(20):
        b = s.sample(10, 1)
        idx = (b.y * 10 + b.x).tolist()
        assert len(set(idx[:5])) == 5 and len(set(idx[5:])) == 5 and all(b.target[:5] == 1)
    b = s.sample(20, 1)  # 10 event pixels asked of 6: those repeat, the other 10 do not
    idx = (b.y * 10 + b.x).tolist()
    assert set(idx[:10]) <= {20, 21, 22, 23, 24, 25} and len(set(idx[10:])) == 10


def test_grad_scaler_steps_as_plain_adam_and_skips_an_overflow():
    from fastev.train.precision import MixedPrecision, precision_for

    cfg = load_settings(["mlp"]).train
    assert precision_for(cfg, torch.device("cpu")).name == "float32"  # CUDA only
    torch.manual_seed(0)
    a, b, idle = (torch.nn.Parameter(torch.randn(3)) for _ in range(3))
    ref = a.detach().clone().requires_grad_(True)
    opts = [torch.optim.Adam([a], lr=0.1), torch.optim.Adam([idle], lr=0.1)]
    amp = MixedPrecision(True, "cpu")  # the scaler's mechanics; the trainer only turns it on for CUDA
    amp.backward((a**2).sum())
    amp.step(opts)  # the idle optimiser (no gradient) is left out, not an error
    plain = torch.optim.Adam([ref], lr=0.1)
    (ref**2).sum().backward()
    plain.step()
    torch.testing.assert_close(a.detach(), ref.detach())
    before, scale = b.detach().clone(), amp.scaler.get_scale()
    opt_b = torch.optim.Adam([b], lr=0.1)
    amp.backward((b * float("inf")).sum())
    amp.step([opt_b])
    assert torch.equal(b.detach(), before) and amp.scaler.get_scale() == scale / 2
    assert amp.skipped == 1 and amp.scalars() == {"grad_scale": scale / 2, "amp_skipped_steps": 1.0}
    again = MixedPrecision(True, "cpu")
    again.load_state_dict(amp.state_dict())  # a resumed run keeps counting
    assert again.skipped == 1 and again.scaler.get_scale() == scale / 2
    assert MixedPrecision(False, "cpu").state_dict() == {} and MixedPrecision(False, "cpu").scalars() == {}


def test_the_preset_trains_and_resumes_on_the_cpu(tiny_scene, tmp_path):
    import json

    from fastev.train.trainer import Trainer

    cfg = load_config(["mlp"], [*TINY_TRAIN, *SMALL_MLP, "train.val_every=0"])
    s = Trainer(tiny_scene, cfg, tmp_path / "run", progress=False).run()
    assert s["precision"] == "float32" and s["steps"] == 2
    rows = [json.loads(l) for l in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert all(r["ldist"] > 0 for r in rows if "ldist" in r) and any("ldist" in r for r in rows)
    tr = Trainer(
        tiny_scene,
        load_config(["mlp"], [*TINY_TRAIN, *SMALL_MLP, "train.steps=3"]),
        tmp_path / "run",
        resume=True,
        progress=False,
    )
    assert tr.step == 2 and len(tr.data.windows) == 30 - 1 - 5  # EventNeRF's end views: frames 6..29


@pytest.mark.parametrize(
    "override, field",
    [
        ("train.mlp.amp=3", "train.mlp.amp"),
        ("train.mlp.ray_bounds=cube", "train.mlp.ray_bounds"),
        ("train.mlp.frame=camera", "train.mlp.frame"),
        ("train.mlp.sphere=[0, 0, 1]", "train.mlp.sphere"),
        ("train.mlp.sphere=[0, 0, 0, -1]", "train.mlp.sphere"),
        ("train.mlp.shared_start_samples=sometimes", "train.mlp.shared_start_samples"),
        ("train.mlp.coarse_samples=1", "train.mlp.coarse_samples"),
        ("train.losses.ldist.weight=-1e-4", "train.losses.ldist.weight"),
        ("train.window.end_frames=first", "train.window.end_frames"),
        ("train.sampling.with_replacement=2", "train.sampling.with_replacement"),
    ],
)
def test_each_new_setting_is_refused_by_name(override, field):
    from fastev.train.run_folder import check_train_config

    with input_error(field, where="command line"):
        check_train_config(load_config(["mlp"], [override])["train"])


def test_settings_refused_against_the_scene_or_the_arch(tiny_scene, tmp_path):
    from fastev.train.run_folder import check_train_config

    with input_error("train.losses.ldist.weight") as e:
        check_train_config(load_config([], ["train.losses.ldist.weight=1e-4"])["train"])
    assert "hashgrid" in e.value.expected  # refused with this arch, not out of range
    with input_error("train.mlp.sphere") as e:  # cameras orbit at 3 m
        _trainer(tiny_scene, tmp_path, "train.mlp.sphere=[0, 0, 0, 1]")
    assert "camera" in e.value.got  # the camera outside it, not a sphere of the wrong form
    with input_error("train.window.end_frames"):  # 30 frames, windows up to 40
        _trainer(tiny_scene, tmp_path, "train.window.max_frames=40")


def test_bench_speed_runs_the_earlier_mlp_set_up_only_when_named():
    from fastev.bench import SPEED_RUN_NAMES, SPEED_RUNS, _speed_plan

    info = {"cpu": "x"}
    assert "mlp (fastev's set-up)" not in _speed_plan({"runs": None}, None, info, [])[0]
    todo = _speed_plan({"runs": ["mlp", "mlp_fastev"]}, None, info, [])[0]
    assert todo == ["mlp (EventNeRF)", "mlp (fastev's set-up)"]
    assert dict((label, p) for label, p, _ in SPEED_RUNS)[SPEED_RUN_NAMES["mlp_fastev"]] == ["mlp", "mlp_fastev"]
    cfg = load_config(["mlp", "mlp_fastev"])["train"]
    assert (
        cfg["mlp"]["amp"],
        cfg["mlp"]["ray_bounds"],
        cfg["mlp"]["frame"],
        cfg["mlp"]["shared_start_samples"],
        cfg["losses"]["ldist"]["weight"],
        cfg["window"]["end_frames"],
        cfg["sampling"]["with_replacement"],
    ) == (False, "box", "world", False, 0.0, "all", True)


# ------------------------------------------------------------------ EventNeRF's own network, where a checkout is given
EVENTNERF = os.environ.get("FASTEV_EVENTNERF")  # the path of a user's EventNeRF checkout (its code is not fastev's)


def _official_column_order(n_freqs: int) -> torch.Tensor:
    """[3 + 6 n_freqs] fastev's encoding column for each of EventNeRF's: it interleaves sin and cos per
    frequency (x, sin f0 x, cos f0 x, sin f1 x, ...), fastev puts every sine before every cosine."""
    idx = list(range(3))
    for i in range(n_freqs):
        idx += [3 + 3 * i + k for k in range(3)] + [3 + 3 * n_freqs + 3 * i + k for k in range(3)]
    return torch.tensor(idx)


@pytest.mark.skipif(EVENTNERF is None, reason="FASTEV_EVENTNERF (the path of an EventNeRF checkout) is not set")
def test_the_network_computes_what_eventnerfs_own_network_computes():
    """fastev's NeRFMLP at the mlp preset's size and EventNeRF's MLPNet (its nerf_network.py, imported from
    the checkout) give the same density and colour once one's weights are copied into the other, the
    encoding's columns reordered: the same function, not an approximation of it."""
    import sys

    from fastev.config import Config
    from fastev.field.mlp import NeRFMLP

    sys.path.insert(0, EVENTNERF)
    try:
        from nerf_network import Embedder, MLPNet
    finally:
        sys.path.remove(EVENTNERF)
    mcfg = Config.from_dict(load_config(["mlp"], ["train.device=cpu"])).train.mlp
    torch.manual_seed(0)
    ours = NeRFMLP(3, mcfg)
    pos = Embedder(3, mcfg.pos_freqs - 1, mcfg.pos_freqs, use_annealing=False)
    dirs = Embedder(3, mcfg.dir_freqs - 1, mcfg.dir_freqs, use_annealing=False)
    theirs = MLPNet(
        D=mcfg.depth,
        W=mcfg.width,
        input_ch=pos.out_dim,
        input_ch_viewdirs=dirs.out_dim,
        skips=[mcfg.skip],
        use_viewdirs=True,
        act=mcfg.activation,
        crop_r=10.0,
        crop_y=(-10.0, 10.0),
    )  # crop wider than the test points: its density mask is EventNeRF's ray bounds, tested above
    P, Q = _official_column_order(mcfg.pos_freqs), _official_column_order(mcfg.dir_freqs)
    with torch.no_grad():
        for i, layer in enumerate(ours.trunk):
            w = layer.weight
            if i == 0:
                w = w[:, P]
            elif i == mcfg.skip + 1:
                w = torch.cat([w[:, : len(P)][:, P], w[:, len(P) :]], 1)
            theirs.base_layers[i][0].weight.copy_(w)
            theirs.base_layers[i][0].bias.copy_(layer.bias)
        for mine, their in ((ours.sigma, theirs.sigma_layers[0]), (ours.feature, theirs.base_remap_layers[0])):
            their.weight.copy_(mine.weight)
            their.bias.copy_(mine.bias)
        w = ours.view.weight
        theirs.rgb_layers[0].weight.copy_(torch.cat([w[:, : mcfg.width], w[:, mcfg.width :][:, Q]], 1))
        theirs.rgb_layers[0].bias.copy_(ours.view.bias)
        theirs.rgb_layers[2].weight.copy_(ours.rgb.weight)
        theirs.rgb_layers[2].bias.copy_(ours.rgb.bias)
        g = torch.Generator().manual_seed(1)
        pts = torch.rand(2000, 3, generator=g) * 2 - 1
        d = torch.nn.functional.normalize(torch.randn(2000, 3, generator=g), dim=-1)
        sigma, rgb = ours(pts, d)
        ref = theirs(pts, d, 0, pos, dirs)
    assert float(sigma.abs().mean()) > 0.1  # a field with density to compare
    torch.testing.assert_close(sigma, ref["sigma"], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(rgb, ref["rgb"], atol=1e-6, rtol=1e-5)
