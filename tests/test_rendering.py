"""fastev.rendering.render_image: whole views, depth along the optical axis."""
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

    out = render_image(plane, dirs, torch.eye(4), chunk=50)
    assert out["depth"].shape == (12, 16)
    np.testing.assert_allclose(out["depth"].numpy(), 3.0, rtol=1e-5)
    # the corner rays are ~50 % longer than the axis: a distance map would not be flat
    assert float(plane(torch.zeros(1, 3), dirs[0, 0][None])["depth"]) > 4.0


def _mlp_renderer(**mlp):
    from fastev.config import load_config
    from fastev.field import make_field
    from fastev.rendering import Renderer

    # fastev's global near / far (the box), which these tests pin down; EventNeRF's sphere: test_mlp_faithful.py
    tcfg = load_config(["mlp", "mlp_fastev"], [f"train.mlp.{k}={v}" for k, v in mlp.items()])["train"]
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
    import pytest

    from fastev.errors import InputError

    with pytest.raises(InputError, match="train.mlp.activation"):
        _mlp_renderer(activation="sine")
    with pytest.raises(InputError, match="train.mlp.sigma_init_gain"):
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

