"""fastev batch MANIFEST --out OUT [--address ray://HOST:PORT | auto] [--gpus-per-task G] [--cpus-per-task N]
[--max-retries N]: every manifest entry's pipeline (convert, priors, train, eval, render) as one task on
a Ray cluster (a local instance by default); the table in OUT/summary.md (docs/CLUSTER.md). A task
whose worker died is run again from its run's newest checkpoint; a finished entry is not run again."""

from __future__ import annotations

from pathlib import Path

from .common import add_ray_args, ray_options


def register(sub) -> None:
    p = sub.add_parser("batch", help="run a manifest of scenes on a Ray cluster", description=__doc__)
    p.add_argument("manifest", help="a YAML list of entries (name, scene or source + convert, presets, overrides)")
    p.add_argument(
        "--out",
        required=True,
        help="the batch folder (runs/NAME, scenes/NAME, summary.md), on a "
        "filesystem every node of the cluster reads and writes",
    )
    add_ray_args(p, "entry")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..batch import SUMMARY_MD, run_batch

    doc = run_batch(args.manifest, args.out, ray_options(args), show_progress=not args.quiet)
    summary = Path(args.out) / SUMMARY_MD
    print(summary.read_text(), end="")
    c = doc["counts"]
    print(f"{c['done']} done, {c['failed']} failed in {doc['wall_s']:.1f} s: {summary}")
    return 0 if c["failed"] == 0 else 1
