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
