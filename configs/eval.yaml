# Evaluation defaults (fastev eval RUN). The protocol is EventNeRF's metric/main.py.
protocol: eventnerf         # eventnerf: per-channel affine fit in log(v^2.2 + 0.1) pooled over all views
also_log_variant: true      # also report the fit in plain log intensity (Robust e-NeRF), labelled
fit_eps: 0.1
fit_gamma: 2.2
log_variant_eps: 0.001
lpips: auto                 # auto: LPIPS (alex) only when the lpips package and its weights are local
max_views: null             # evaluate at most this many ground-truth views (null: all)
chunk_rays: 16384
