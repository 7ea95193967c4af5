"""fastev.rendering: whole views (depth along the optical axis, inference with early termination and a
sample budget) and the MLP renderer."""

from __future__ import annotations

import numpy as np
import torch

from fastev.rendering import render_image
from fastev.scene.camera import PinholeCamera


def test_render_image_depth_is_along_the_optical_axis():
    # a stand-in renderer whose rays all hit the world plane z = 3 (camera at the origin looking down +z):
    # it returns the distance along each ray, as the volume renderer does; a depth map holds z = 3 everywhere
    cam = PinholeCamera.from_fov(16, 12, 90.0)
    dirs = torch.from_numpy(cam.pixel_directions())

    def plane(rays_o, rays_d):
        t = (3.0 - rays_o[:, 2]) / rays_d[:, 2]
        n = rays_o.shape[0]
        return {"color": torch.full((n, 1), 0.5), "depth": t, "opacity": torch.ones(n)}

    class Plane:
        render_inference = staticmethod(plane)

    out = render_image(Plane(), dirs, torch.eye(4), chunk=50)
    assert out["depth"].shape == (12, 16)
    np.testing.assert_allclose(out["depth"].numpy(), 3.0, rtol=1e-5)
    # the corner rays are ~50 % longer than the axis: a distance map would not be flat
    assert float(plane(torch.zeros(1, 3), dirs[0, 0][None])["depth"]) > 4.0


def _mlp_renderer(**mlp):
    from fastev.config import load_settings
    from fastev.field import make_field
    from fastev.rendering import Renderer

    # fastev's global near / far (the box), which these tests pin down; EventNeRF's sphere: test_mlp_faithful.py
    tcfg = load_settings(["mlp", "mlp_fastev"], [f"train.mlp.{k}={v}" for k, v in mlp.items()]).train
    field = make_field("mlp", [[-1, -1, -1], [1, 1, 1]], 1, tcfg)
    return Renderer(field, tcfg, near=1.0, far=5.0, background=0.6)


def test_mlp_render_ends_the_last_interval_at_far_so_the_background_shows():
    # EventNeRF (NeRF++) ends a ray's last interval at the scene's sphere; NeRF's 1e10 made any density
    # at the last sample opaque, so a faint fog hid the constant background (an MLP rendered
    # nothing else). A constant density s from the first sample to far must leave transmittance
    # exp(-s (far - z0)); unjittered, z0 is the middle of the first of 16 coarse bins over [1, 5].
    r = _mlp_renderer(coarse_samples=16, fine_samples=16)
    s = 0.05
    for net in (r.field.coarse, r.field.fine):
        net.forward = lambda p, d: (torch.full((p.shape[0],), s), torch.full((p.shape[0], 1), 0.2))
    rays_o = torch.zeros(8, 3)
    rays_d = torch.nn.functional.normalize(torch.randn(8, 3, generator=torch.Generator().manual_seed(0)), dim=-1)
    out = r(rays_o, rays_d, jitter=None)
    expected = 1 - np.exp(-s * (5.0 - 1.125))
    np.testing.assert_allclose(out["opacity"].numpy(), expected, rtol=1e-4)
    np.testing.assert_allclose(out["color"][:, 0].numpy(), 0.2 * expected + 0.6 * (1 - expected), rtol=1e-4)


def test_mlp_density_head_has_eventnerfs_init_and_a_live_gradient():
    # Xavier gain 5 and an N(0, 25) bias on the density head (EventNeRF's weights_init), softplus not
    # relu: the density's gradient is never exactly zero, so one bad step cannot kill the field
    torch.manual_seed(0)
    biases = torch.stack([_mlp_renderer().field.fine.sigma.bias.detach()[0] for _ in range(64)])
    assert 3.5 < float(biases.std()) < 6.5
    net = _mlp_renderer().field.fine
    p = torch.rand(256, 3, requires_grad=True)
    sigma, rgb = net(p, torch.nn.functional.normalize(torch.randn(256, 3), dim=-1))
    assert bool((sigma >= 0).all()) and rgb.shape == (256, 1)
    sigma.sum().backward()
    assert float(net.sigma.weight.grad.abs().sum()) > 0
    # the default-init, relu alternative stays available for comparison
    relu = _mlp_renderer(activation="relu", sigma_init_gain=0).field.fine
    assert float(relu.sigma.bias.detach().abs()) < 1.0


def test_mlp_settings_are_checked_by_name():
    from error_support import input_error

    with input_error("train.mlp.activation", where="command line"):
        _mlp_renderer(activation="sine")
    with input_error("train.mlp.sigma_init_gain", where="command line"):
        _mlp_renderer(sigma_init_gain=-1)


def test_mlp_initial_optical_depth_finds_a_network_that_starts_empty():
    # EventNeRF's N(0, 25) density-head bias: at a strongly negative draw a network has no density
    # anywhere and almost no gradient (thousands of steps at the empty scene's PSNR)
    field = _mlp_renderer().field
    with torch.no_grad():
        field.fine.sigma.bias.fill_(-30.0)
        field.coarse.sigma.bias.fill_(8.0)
    depth = field.initial_optical_depth()
    diag = 2 * np.sqrt(3.0)
    assert depth["fine"] < 1e-9
    assert depth["coarse"] > diag  # density above 1 / m across the box
    state = torch.get_rng_state()
    field.initial_optical_depth()
    assert torch.equal(state, torch.get_rng_state())  # the training's random stream is untouched


# ---------------------------------------------------------------------------- hashgrid inference
class _Sphere(torch.nn.Module):
    """A stand-in hashgrid field: density ``inside`` within radius 0.5 of the origin, ``outside`` elsewhere
    in the box [-1, 1]^3; intensity varying with position (so merged samples could show a wrong one)."""

    arch, channels = "hashgrid", 1

    def __init__(self, inside: float, outside: float):
        super().__init__()
        self.inside, self.outside = inside, outside
        self.register_buffer("aabb", torch.tensor([-1.0, -1.0, -1.0, 1.0, 1.0, 1.0]))
        self.calls = 0

    def density(self, x):  # x: [N, 3] world points, metres
        return torch.where(x.norm(dim=1) < 0.5, self.inside, self.outside)

    def forward(self, x, d):  # x, d: [N, 3]
        self.calls += x.shape[0]
        return self.density(x), (0.5 + 0.4 * torch.sin(3 * x[:, :1]) * torch.cos(2 * x[:, 1:2]))


def _sphere_renderer(inside: float, outside: float, **hashgrid):
    from fastev.config import load_settings
    from fastev.rendering import Renderer

    tcfg = load_settings(
        [], [f"train.hashgrid.{k}={v}" for k, v in {"grid_resolution": 16, "step_size": 0.02, **hashgrid}.items()]
    ).train
    return Renderer(_Sphere(inside, outside), tcfg, near=0.5, far=5.0, background=0.6)


def _rays(n: int, seed: int = 0):
    """[n, 3] origins on a sphere of radius 3 and [n, 3] unit directions: most towards the centre, one in
    ten away from the box."""
    g = torch.Generator().manual_seed(seed)
    o = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1) * 3.0
    d = torch.nn.functional.normalize(-o + torch.randn(n, 3, generator=g) * 0.3, dim=-1)
    d[::10] = -d[::10]
    return o.contiguous(), d.contiguous()


def test_inference_stops_rays_behind_an_opaque_surface_and_renders_as_the_training_forward():
    r = _sphere_renderer(
        inside=200.0,
        outside=0.05,
        render_max_samples=1024,  # opaque within 10 of the ~200
        step_size=0.005,
    )  # steps across; no ray merged
    r.update_grid(0)  # the fog's cells empty, the sphere's occupied
    assert 0.01 < r.grid.occupancy_fraction() < 0.2
    o, d = _rays(300)
    with torch.no_grad():
        ref = r(o, d)
    r.field.calls = 0
    out = r.render_inference(o, d)
    assert 0 < int(out["n_samples"]) == r.field.calls < 0.4 * int(ref["n_samples"])  # the far sides never evaluated
    assert float(ref["opacity"].max()) > 0.99 and float(ref["opacity"].min()) == 0.0  # some rays hit, some miss
    np.testing.assert_allclose(out["opacity"].numpy(), ref["opacity"].numpy(), atol=2e-4)
    np.testing.assert_allclose(out["color"].numpy(), ref["color"].numpy(), atol=2e-4)
    hit = ref["opacity"] > 0.5
    np.testing.assert_allclose(out["depth"][hit].numpy(), ref["depth"][hit].numpy(), rtol=1e-3)
    # a threshold of 0 evaluates every sample, as the training forward
    r.render_min_transmittance = 0.0
    assert int(r.render_inference(o, d)["n_samples"]) == int(ref["n_samples"])


def test_inference_samples_a_ray_over_the_budget_at_a_coarser_step():
    from fastev.rendering import coarsen_samples

    r = _sphere_renderer(inside=1.5, outside=1.5)  # a flat fog: a full grid, every ray at length
    o, d = _rays(200, seed=1)
    s = r.march(o, d)
    count = s.packed_info[:, 1].long()
    assert int(count.max()) > 60
    c = coarsen_samples(s, 16)
    new_count = c.packed_info[:, 1].long()
    assert bool((new_count == count.clamp(max=16)).all())  # the budget exactly, or the ray's own
    lengths = torch.zeros(200).index_add_(0, s.ray_indices, s.t_ends - s.t_starts)
    new_lengths = torch.zeros(200).index_add_(0, c.ray_indices, c.t_ends - c.t_starts)
    np.testing.assert_allclose(new_lengths.numpy(), lengths.numpy(), rtol=1e-5, atol=1e-6)
    starts = c.packed_info[:, 0].long()
    assert bool((c.ray_indices[starts[new_count > 0]] == torch.nonzero(new_count > 0).squeeze(1)).all())
    assert bool(
        (
            c.t_starts[1:][c.ray_indices[1:] == c.ray_indices[:-1]]
            >= c.t_starts[:-1][c.ray_indices[1:] == c.ray_indices[:-1]]
        ).all()
    )  # in order along each ray
    # a constant density keeps its optical depth exactly; the colour moves by the field's variation only
    with torch.no_grad():
        ref = r(o, d)
    r.render_max_samples = 16
    out = r.render_inference(o, d)
    assert int(out["n_samples"]) <= 16 * 200
    np.testing.assert_allclose(out["opacity"].numpy(), ref["opacity"].numpy(), atol=1e-5)
    np.testing.assert_allclose(out["color"].numpy(), ref["color"].numpy(), atol=5e-3)
    assert coarsen_samples(s, int(count.max())) is s  # no ray over the budget: unchanged


def test_coarsened_runs_are_spread_evenly_and_keep_empty_cells_empty():
    from fastev.rendering import coarsen_samples
    from fastev_kernels.marching import PackedSamples

    # one ray: lattice samples 0-3 and 6-9 of 0.1 m (cells 4, 5 empty), then a ray of two samples
    k = torch.tensor([0, 1, 2, 3, 6, 7, 8, 9, 0, 1], dtype=torch.float32)
    s = PackedSamples(
        torch.tensor([0] * 8 + [1] * 2), k * 0.1, k * 0.1 + 0.1, torch.tensor([[0, 8], [8, 2]], dtype=torch.int32)
    )
    c = coarsen_samples(s, 3)  # ray 0: runs of samples [0, 2), [2, 5), [5, 8) of its 8
    assert c.packed_info.tolist() == [[0, 3], [3, 2]] and c.ray_indices.tolist() == [0, 0, 0, 1, 1]
    # contiguous runs: centred on their span; the run 2, 3, 6 straddles the gap: on its middle member (3)
    # with its members' summed length, 0.3 m
    np.testing.assert_allclose(c.t_starts.numpy(), [0.0, 0.35 - 0.15, 0.7, 0.0, 0.1], atol=1e-6)
    np.testing.assert_allclose(c.t_ends.numpy(), [0.2, 0.35 + 0.15, 1.0, 0.1, 0.2], atol=1e-6)


def test_render_inference_settings_are_checked_by_name(tiny_scene, tmp_path):
    from error_support import input_error
    from fastev.config import load_config

    for key, bad in (("render_max_samples", 0), ("render_min_transmittance", 1.0), ("render_min_transmittance", -0.1)):
        with input_error(f"train.hashgrid.{key}", where="command line"):
            load_config([], [f"train.hashgrid.{key}={bad}"])
