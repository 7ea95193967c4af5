"""Volume rendering of rays through a field.

``hashgrid``: occupancy-grid ray marching and compositing with the Taichi kernels.
``mlp``: EventNeRF's stratified coarse + importance-sampled fine passes, in torch (the baseline,
as the original renders it). ``train.mlp.ray_bounds`` box: every ray from the global near to far
(the scene box seen from every camera), cut into equal bins with one jittered sample each; sphere:
EventNeRF's, each ray from 1e-4 sphere radii in front of its camera to where it leaves the scene's
sphere (``fastev.sphere``), its coarse points evenly spaced from near to far, each jittered between
the middles to its neighbours. With ``pairs`` (a window's start rays, then its end rays) and
``train.mlp.shared_start_samples`` the start rays take the end rays' depths (coarse and fine) and far
bound, as EventNeRF renders its previous pose.
Both add the constant background through the remaining transmittance: C = sum w c + T bg.

Whole views (:func:`render_image`: validation, eval, render) go through :meth:`Renderer.render_inference`:
no autograd, and for the hash grid two savings that a training step cannot have. Rays stop once their
transmittance is below ``render_min_transmittance`` (the field is evaluated in rounds of samples, so the
samples behind an opaque surface are never evaluated), and a ray with more than ``render_max_samples``
samples in occupied cells (every ray while the occupancy grid is still full, early in training) is
sampled at a coarser step (:func:`coarsen_samples`).
"""

from __future__ import annotations

import torch

from fastev_kernels import value_checks
from fastev_kernels.compositing import composite
from fastev_kernels.marching import PackedSamples, march_rays
from fastev_kernels.occupancy import OccupancyGrid

from .field.base import Field
from .losses import distortion_loss
from .settings.train import TrainSettings
from .sphere import sphere_exit
from .timing import PHASES

__all__ = ["Renderer", "coarsen_samples", "scene_near_far", "SPHERE_NEAR"]

SPHERE_NEAR = 1e-4  # EventNeRF's min_depth: rays start this many sphere radii in front of the camera
_TINY = 1e-6  # EventNeRF's (NeRF++'s) TINY_NUMBER, in the transmittance and the importance sampling
# samples per ray of the first inference round, doubled each round after: a ray into an opaque surface
# ends within the first few, and each round costs a host sync and a few kernel launches
_FIRST_ROUND_SAMPLES = 32


def scene_near_far(aabb, camera_centres: torch.Tensor) -> tuple[float, float]:
    """Near and far (metres) covering the scene's bounding sphere from every camera centre."""
    a = torch.as_tensor(aabb, dtype=torch.float32)
    centre, radius = (a[:3] + a[3:]) / 2, float(torch.linalg.norm(a[3:] - a[:3]) / 2)
    dist = torch.linalg.norm(camera_centres.float().cpu() - centre, dim=-1)
    return max(1e-3, float(dist.min()) - radius), float(dist.max()) + radius


class Renderer(torch.nn.Module):
    """Renders rays with ``field``; owns the occupancy grid of a hashgrid field.

    near, far: metres along the ray; background: display value of the constant background; sphere:
    (centre (3 metres), radius metres) of the scene's sphere (``fastev.sphere.scene_sphere``), which the
    mlp field needs with ``train.mlp.ray_bounds`` or ``train.mlp.frame`` sphere.
    """

    def __init__(
        self,
        field: Field,
        train: TrainSettings,
        near: float,
        far: float,
        background: float,
        sphere: tuple | None = None,
    ):
        super().__init__()
        self.field = field
        self.near, self.far = float(near), float(far)
        self.background = float(background)
        if field.arch == "hashgrid":
            hc = train.hashgrid
            self.grid = OccupancyGrid(
                field.aabb.tolist(),
                resolution=hc.grid_resolution,
                n_cascades=hc.grid_cascades,
                ema_decay=hc.grid_ema_decay,
                threshold=hc.grid_threshold,
                warmup_steps=hc.grid_warmup_steps,
                update_every=hc.grid_update_every,
            )
            self.step_size = hc.step_size
            self.max_samples = hc.max_samples_per_ray
            self.render_max_samples = hc.render_max_samples
            self.render_min_transmittance = hc.render_min_transmittance
        else:
            mc = train.mlp
            self.grid = None
            self.n_coarse, self.n_fine = mc.coarse_samples, mc.fine_samples
            self.bounds = mc.ray_bounds
            self.shared_start = mc.shared_start_samples
            self.distortion = train.losses.ldist.weight > 0
            self.amp = mc.amp  # float16 autocast of the networks on CUDA (fastev.train.precision)
            if sphere is None and "sphere" in (self.bounds, mc.frame):
                raise ValueError("train.mlp.ray_bounds / frame sphere need the scene's sphere")
            if sphere is not None:
                self.register_buffer("sphere_centre", torch.tensor(sphere[0], dtype=torch.float32), persistent=False)
                self.sphere_radius = float(sphere[1])
                if mc.frame == "sphere":
                    field.use_frame(sphere[0], sphere[1])

    def update_grid(self, step: int) -> bool:
        if self.grid is None:
            return False
        with torch.no_grad():
            return self.grid.update(step, self.field.density, self.step_size)

    def reopen_grid(
        self,
        rays_o: torch.Tensor,  # [N, 3] world origins, metres
        rays_d: torch.Tensor,  # [N, 3] unit directions
    ) -> int:
        """Open the occupancy-grid cells these rays cross between near and far (see
        ``OccupancyGrid.open_along_rays``); the number of cells opened (0 for the mlp field)."""
        if self.grid is None or rays_o.shape[0] == 0:
            return 0
        return self.grid.open_along_rays(rays_o.detach(), rays_d.detach(), self.near, self.far)

    def forward(
        self,
        rays_o: torch.Tensor,  # [R, 3] world origins, metres
        rays_d: torch.Tensor,  # [R, 3] unit directions
        jitter: torch.Tensor | None = None,  # [R] in [0, 1): training jitter
        samples: PackedSamples | None = None,  # hashgrid: these rays' samples from :meth:`march`
        pairs: bool = False,  # the rays are a window's start rays, then its end rays (R/2 each)
    ) -> dict[str, torch.Tensor]:
        """Returns color [R, C] (background included), depth [R] (expected depth, metres, normalised
        by opacity), opacity [R], n_samples (int tensor); mlp adds color_coarse [R, C] and, with
        ``pairs`` and a distortion-loss weight > 0, distortion [R/2]: the end rays' distortion loss,
        coarse + fine, in the field's length unit (metres, or sphere radii in the sphere's frame)."""
        if self.grid is not None:
            return self._render_hashgrid(rays_o, rays_d, jitter, samples)
        return self._render_mlp(rays_o, rays_d, jitter, pairs)

    # ------------------------------------------------------------------ hashgrid
    def march(
        self,
        rays_o: torch.Tensor,  # [R, 3] world origins, metres
        rays_d: torch.Tensor,  # [R, 3] unit directions
        jitter: torch.Tensor | None = None,  # [R] in [0, 1): training jitter
    ) -> PackedSamples:
        """The hashgrid field's samples of these rays (occupancy-grid marching, no gradients)."""
        with torch.no_grad(), PHASES("marching"):
            return march_rays(
                rays_o,
                rays_d,
                self.grid,
                near=self.near,
                far=self.far,
                step_size=self.step_size,
                max_samples_per_ray=self.max_samples,
                jitter=jitter,
            )

    def _render_hashgrid(self, rays_o, rays_d, jitter, samples: PackedSamples | None = None):
        s = self.march(rays_o, rays_d, jitter) if samples is None else samples
        R, C = rays_o.shape[0], self.field.channels
        if s.ray_indices.numel() == 0:
            zeros = rays_o.new_zeros(R)
            return {
                "color": rays_o.new_full((R, C), self.background),
                "depth": zeros,
                "opacity": zeros,
                "n_samples": torch.tensor(0),
            }
        mid = (s.t_starts + s.t_ends) * 0.5
        dirs = rays_d.index_select(0, s.ray_indices)  # [S, 3]: gathered once, for the positions and the colour
        pos = rays_o.index_select(0, s.ray_indices) + dirs * mid[:, None]
        with PHASES("field (encoding + MLP)"):
            sigma, rgb = self.field(pos.contiguous(), dirs)
        with PHASES("compositing"):
            color, depth, opacity, _ = composite(
                sigma.contiguous(), rgb.contiguous(), s.t_starts, s.t_ends, s.packed_info
            )
        return {
            "color": color + (1 - opacity)[:, None] * self.background,
            "depth": depth / opacity.clamp(min=1e-6),
            "opacity": opacity,
            "n_samples": torch.tensor(int(s.ray_indices.numel())),
        }

    @torch.no_grad()
    def render_inference(
        self,
        rays_o: torch.Tensor,  # [R, 3] world origins, metres
        rays_d: torch.Tensor,  # [R, 3] unit directions
    ) -> dict[str, torch.Tensor]:
        """:meth:`forward` without gradients or jitter, for whole views: color [R, C] (background
        included), depth [R] metres along the ray (normalised by opacity), opacity [R], n_samples (the
        field evaluations). The mlp field renders as in :meth:`forward`; the hash grid as the module
        docstring says, which differs from :meth:`forward` by at most ``render_min_transmittance`` in colour
        and opacity where no ray has more than ``render_max_samples`` samples."""
        if self.grid is None:
            return self._render_mlp(rays_o, rays_d, None)
        s = coarsen_samples(self.march(rays_o, rays_d), self.render_max_samples)
        R, C = rays_o.shape[0], self.field.channels
        start, count = s.packed_info[:, 0].long(), s.packed_info[:, 1].long()
        color, depth = rays_o.new_zeros(R, C), rays_o.new_zeros(R)
        trans = rays_o.new_ones(R)  # transmittance after each ray's samples so far
        alive = torch.nonzero(count > 0).squeeze(1)  # [A] rays with samples left and light passing
        start_a, count_a, trans_a = start[alive], count[alive], trans[alive]
        done, size, evaluated = 0, _FIRST_ROUND_SAMPLES, 0
        # the rounds' inputs are made here from the marched (checked) rays: no value checks, which cost a
        # few reductions per op call; a non-finite field still shows as NaN in the output
        with value_checks(False):
            while alive.numel():
                n = (count_a - done).clamp(max=size)  # [A] > 0: this round's samples of each alive ray
                first = torch.cumsum(n, 0) - n
                total = int(first[-1] + n[-1])
                of = torch.repeat_interleave(torch.arange(alive.numel(), device=n.device), n, output_size=total)
                idx = (start_a + done - first)[of] + torch.arange(total, device=n.device)
                rays = alive[of]
                t0, t1 = s.t_starts[idx], s.t_ends[idx]
                pos = torch.addcmul(rays_o[rays], rays_d[rays], ((t0 + t1) * 0.5)[:, None])
                with PHASES("field (encoding + MLP)"):
                    sigma, rgb = self.field(pos, rays_d[rays])
                with PHASES("compositing"):
                    # threshold 0: a round's opacity is then exactly 1 - its transmittance; rays stop between rounds
                    c, d, o, _ = composite(
                        sigma.contiguous(),
                        rgb.contiguous(),
                        t0,
                        t1,
                        torch.stack((first, n), dim=1).to(torch.int32),
                        transmittance_threshold=0.0,
                    )
                color.index_add_(0, alive, c * trans_a[:, None])
                depth.index_add_(0, alive, d * trans_a)
                trans_a = (trans_a * (1.0 - o)).clamp(min=0.0)  # a round's opacity may round to just above 1
                trans.index_copy_(0, alive, trans_a)
                evaluated += total
                done += size
                size *= 2
                keep = torch.nonzero((trans_a >= self.render_min_transmittance) & (count_a > done)).squeeze(1)
                alive, start_a, count_a, trans_a = alive[keep], start_a[keep], count_a[keep], trans_a[keep]
        opacity = 1.0 - trans
        return {
            "color": color + trans[:, None] * self.background,
            "depth": depth / opacity.clamp(min=1e-6),
            "opacity": opacity,
            "n_samples": torch.tensor(evaluated),
        }

    # ------------------------------------------------------------------ mlp (EventNeRF)
    def ray_bounds(
        self,
        rays_o: torch.Tensor,  # [R, 3] world origins, metres
        rays_d: torch.Tensor,  # [R, 3] unit directions
    ) -> tuple[torch.Tensor, torch.Tensor]:  # near [R], far [R], metres along the ray
        """Where each ray's samples start and end (``train.mlp.ray_bounds``)."""
        R = rays_o.shape[0]
        if self.bounds == "box":
            return rays_o.new_full((R,), self.near), rays_o.new_full((R,), self.far)
        near = SPHERE_NEAR * self.sphere_radius
        far = sphere_exit(rays_o, rays_d, self.sphere_centre, self.sphere_radius).clamp(min=near)
        return rays_o.new_full((R,), near), far

    def _coarse_depths(
        self,
        near: torch.Tensor,
        far: torch.Tensor,  # [R] metres
        train: bool,
    ) -> torch.Tensor:  # [R, n_coarse]
        R, n, dev = near.shape[0], self.n_coarse, near.device
        if self.bounds == "box":  # n equal bins between the global near and far, one sample in each
            t = torch.linspace(self.near, self.far, n + 1, device=dev)
            lo, hi = t[:-1].expand(R, -1), t[1:].expand(R, -1)
            u = torch.rand(R, n, device=dev) if train else torch.full_like(lo, 0.5)
            return lo + (hi - lo) * u
        # EventNeRF: n points from near to far, each jittered between the middles to its neighbours
        step = (far - near) / max(1, n - 1)
        z = near[:, None] + torch.arange(n, device=dev, dtype=near.dtype) * step[:, None]
        if not train:
            return z
        mids = 0.5 * (z[:, 1:] + z[:, :-1])
        upper = torch.cat([mids, z[:, -1:]], dim=-1)
        lower = torch.cat([z[:, :1], mids], dim=-1)
        return lower + (upper - lower) * torch.rand_like(z)

    def _render_mlp(self, rays_o, rays_d, jitter, pairs: bool = False):
        R, train = rays_o.shape[0], jitter is not None
        share = pairs and self.shared_start
        lead = R // 2 if share else 0  # rays [lead:] draw the samples; with sharing the start rays take them

        def both(x):  # the drawing rays' tensor for every ray
            return torch.cat([x, x]) if share else x

        near, far = self.ray_bounds(rays_o[lead:], rays_d[lead:])
        z_coarse = self._coarse_depths(near, far, train)
        far_all = both(far)
        coarse = self._dense(self.field.coarse, rays_o, rays_d, both(z_coarse), far_all)
        with torch.no_grad():
            mids = 0.5 * (z_coarse[:, 1:] + z_coarse[:, :-1])
            z_fine = _sample_pdf(
                mids,
                coarse["weights"][lead:, 1:-1],
                self.n_fine,
                deterministic=not train,
                width_eps=_TINY * float(self.field.length_unit),
            )
        z_all, _ = torch.sort(torch.cat([z_coarse, z_fine], dim=-1), dim=-1)
        z_all = both(z_all)
        fine = self._dense(self.field.fine, rays_o, rays_d, z_all, far_all)
        out = {
            "color": fine["color"],
            "depth": fine["depth"],
            "opacity": fine["opacity"],
            "color_coarse": coarse["color"],
            "n_samples": torch.tensor(R * (self.n_coarse + z_all.shape[1])),
        }
        if pairs and self.distortion:  # EventNeRF regularises its end rays only, at both levels
            end, unit = slice(R // 2, None), float(self.field.length_unit)
            out["distortion"] = sum(
                distortion_loss(level["weights"][end], torch.cat([z[end], far_all[end, None]], dim=-1) / unit)
                for level, z in ((coarse, both(z_coarse)), (fine, z_all))
            )
        return out

    def _dense(
        self,
        net,
        rays_o,
        rays_d,
        z: torch.Tensor,  # [R, S] sorted sample depths, metres along the ray
        far: torch.Tensor,
    ):  # [R] where the last sample's interval ends, metres
        R, S = z.shape
        pos = rays_o[:, None, :] + rays_d[:, None, :] * z[..., None]
        dirs = rays_d[:, None, :].expand(R, S, 3)
        # EventNeRF's autocast changes the networks only (their linear layers run in float16, the density's
        # softplus in float32): the sampling and compositing ops run in float32 under it too
        with PHASES("field (encoding + MLP)"), torch.autocast("cuda", torch.float16, enabled=self.amp and pos.is_cuda):
            sigma, rgb = self.field.query(net, pos.reshape(-1, 3), dirs.reshape(-1, 3))
        sigma, rgb = sigma.reshape(R, S), rgb.reshape(R, S, -1)
        # the last sample's segment ends at `far` (EventNeRF / NeRF++ end it at the scene's sphere), so the
        # constant background shows through what the field leaves; NeRF's 1e10 would hide it behind any density
        delta = torch.cat([z[:, 1:] - z[:, :-1], (far[:, None] - z[:, -1:]).clamp(min=0.0)], dim=-1)
        alpha = 1 - torch.exp(-sigma * delta)
        trans = torch.cumprod(1 - alpha + _TINY, dim=-1)  # [R, S] transmittance after each sample
        w = alpha * torch.cat([torch.ones_like(alpha[:, :1]), trans[:, :-1]], dim=-1)
        opacity = w.sum(-1)
        color = (w[..., None] * rgb).sum(1) + trans[:, -1:] * self.background
        depth = (w * z).sum(-1) / opacity.clamp(min=1e-6)
        return {"color": color, "depth": depth, "opacity": opacity, "weights": w}


def _sample_pdf(
    bins: torch.Tensor,  # [R, B+1] bin edges
    weights: torch.Tensor,  # [R, B]
    n: int,
    deterministic: bool,
    width_eps: float = _TINY,
) -> torch.Tensor:  # [R, n]
    """Inverse-transform sampling of the coarse weights (NeRF's hierarchical sampling, with EventNeRF's
    constants; ``width_eps``: its 1e-6 added to each bin's width, in the bins' unit: metres)."""
    w = weights + _TINY
    pdf = w / w.sum(-1, keepdim=True)
    cdf = torch.cat([torch.zeros_like(pdf[:, :1]), torch.cumsum(pdf, -1)], -1)
    if deterministic:
        u = torch.linspace(0, 1, n, device=bins.device).expand(cdf.shape[0], n).contiguous()
    else:
        u = torch.rand(cdf.shape[0], n, device=bins.device)
    idx = torch.searchsorted(cdf, u, right=True)
    below = (idx - 1).clamp(min=0)
    above = idx.clamp(max=cdf.shape[-1] - 1)
    cdf_lo, cdf_hi = cdf.gather(1, below), cdf.gather(1, above)
    b_lo, b_hi = bins.gather(1, below), bins.gather(1, above)
    denom = torch.where(cdf_hi - cdf_lo < _TINY, torch.ones_like(cdf_lo), cdf_hi - cdf_lo)
    return b_lo + (u - cdf_lo) / denom * (b_hi - b_lo + width_eps)


def coarsen_samples(s: PackedSamples, max_samples: int) -> PackedSamples:
    """``s`` with each ray that has more than ``max_samples`` samples sampled at a coarser step: its ``n``
    samples are merged into ``max_samples`` runs of consecutive ones, run ``j`` holding samples
    ``[floor(j n / max_samples), floor((j + 1) n / max_samples))`` (so just past the budget most samples stay
    single). A run becomes one sample at the midpoint of its middle member with the run's summed length:
    the optical depth of a constant density is kept exactly, and the gaps between a run's members (empty
    cells) stay empty. Rays with at most ``max_samples`` samples keep theirs; ``s`` itself when no ray has more.

    Args:
        s: packed samples, a ray's samples contiguous and in order (as :func:`march_rays` packs them).
        max_samples: samples per ray at most, >= 1.
    """
    start, count = s.packed_info[:, 0].long(), s.packed_info[:, 1].long()
    if count.numel() == 0 or int(count.max()) <= max_samples:
        return s
    device = count.device
    runs = count.clamp(max=max_samples)  # [R] samples after
    run_start = torch.cumsum(runs, 0) - runs
    n_runs = int(run_start[-1] + runs[-1])
    ray = torch.repeat_interleave(torch.arange(count.numel(), device=device), runs, output_size=n_runs)
    j = torch.arange(n_runs, device=device) - run_start[ray]  # [G] run in its ray
    n, g = count[ray], runs[ray]
    lo = torch.div(j * n, g, rounding_mode="floor")  # [G] first member
    members = torch.div((j + 1) * n, g, rounding_mode="floor") - lo  # [G] >= 1
    first = start[ray] + lo
    # a run's length from a running sum (float64: exact enough over millions of samples), so that the
    # per-sample work is one subtraction and one cumsum
    widths = s.t_ends - s.t_starts
    upto = torch.cumsum(widths.double(), 0)
    length = (upto[first + members - 1] - upto[first] + widths[first]).to(s.t_starts.dtype)
    # the run's centre where its members are contiguous (the midpoint rule of the merged interval); where
    # an empty cell splits it, the midpoint of its middle member (the centre may lie in the empty cell)
    last = first + members - 1
    span_lo, span_hi = s.t_starts[first], s.t_ends[last]
    middle = first + torch.div(members - 1, 2, rounding_mode="floor")
    contiguous = (span_hi - span_lo) - length < 0.5 * length / members  # a gap skips one lattice step at least
    mid = torch.where(contiguous, (span_lo + span_hi) * 0.5, (s.t_starts[middle] + s.t_ends[middle]) * 0.5)
    info = torch.stack((run_start, runs), dim=1).to(torch.int32)
    return PackedSamples(ray, (mid - length * 0.5).contiguous(), (mid + length * 0.5).contiguous(), info)


@torch.no_grad()
def render_image(
    renderer: Renderer,
    dirs_cam: torch.Tensor,  # [H, W, 3] unit camera-frame directions
    c2w: torch.Tensor,  # [4, 4] camera-to-world, OpenCV axes
    chunk: int = 16384,
) -> dict[str, torch.Tensor]:
    """Render a whole view (:meth:`Renderer.render_inference`, ``chunk`` rays at a time): color [H, W, C] in
    [0, 1], depth [H, W] metres along the optical axis (the camera-frame z of the expected hit, as depth
    maps and the simulator's ground truth are; the renderer's per-ray depth is the distance along the
    ray), opacity [H, W]."""
    from .scene.camera import rays_from_directions

    H, W, _ = dirs_cam.shape
    d = dirs_cam.reshape(-1, 3)
    outs: dict[str, list[torch.Tensor]] = {"color": [], "depth": [], "opacity": []}
    for i in range(0, d.shape[0], chunk):
        o, dw = rays_from_directions(d[i : i + chunk], c2w)
        r = renderer.render_inference(o, dw)
        for k in outs:
            outs[k].append(r[k])
    z_depth = torch.cat(outs["depth"]) * d[:, 2]  # distance along the unit ray -> optical-axis depth
    return {
        "color": torch.cat(outs["color"]).reshape(H, W, -1),
        "depth": z_depth.reshape(H, W),
        "opacity": torch.cat(outs["opacity"]).reshape(H, W),
    }
