"""``fastev batch MANIFEST --out OUT``: every manifest entry's pipeline as one Ray task.

The manifest is checked first (every problem named at once, nothing started); an entry whose run
folder already holds its result (``batch_result.json``) is kept and not run again; the others run on
the Ray cluster (a local instance by default). The batch's table, ``OUT/summary.json`` and
``OUT/summary.md``, is rewritten atomically each time a task ends. Layout of OUT (on a filesystem
every node reads and writes): ``runs/NAME/`` (the run folders), ``scenes/NAME/`` (converted sources).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from .errors import InputError
from .io_utils import write_json, write_text
from .manifest import BatchEntry, ManifestError, read_manifest
from .pipeline import ENTRY_FILE, entry_run_dir, finished_result, run_entry
from .progress import PROGRESS_EVERY_S
from .runner import Outcome, RayOptions, RunSpec, gpus_per_task, ray_session, run_ray
from .train.run_folder import check_output_folder

__all__ = ["plan_batch", "run_batch", "summary_table"]

SUMMARY_JSON, SUMMARY_MD = "summary.json", "summary.md"


def _normalised(settings: dict) -> dict:
    return json.loads(json.dumps(settings))  # tuples -> lists, as the file holds them


def plan_batch(manifest: str | Path, out: str | Path) -> tuple[list[BatchEntry], dict[str, dict]]:
    """(the manifest's checked entries, the result rows of those already finished in ``out``). An entry
    whose run folder was made with other settings is refused (its results would not be the entry's)."""
    manifest = Path(manifest)
    check_output_folder(out, "--out")
    entries = read_manifest(manifest)
    finished, errors = {}, []
    for e in entries:
        run_dir = entry_run_dir(out, e.name)
        try:
            recorded = json.loads((run_dir / ENTRY_FILE).read_text())
        except (OSError, ValueError):
            recorded = None
        if recorded is not None and recorded != _normalised(e.settings()):
            changed = sorted(
                k for k in set(recorded) | set(e.settings()) if recorded.get(k) != _normalised(e.settings()).get(k)
            )
            errors.append(
                InputError(
                    manifest,
                    e.label(),
                    f"the settings its run folder {run_dir} was made with "
                    "(remove that folder, or give the entry another name, to run it with new ones)",
                    f"other {', '.join(changed)}",
                )
            )
            continue
        row = finished_result(run_dir)
        if row is not None:
            finished[e.name] = row
    if errors:
        raise ManifestError(errors)
    return entries, finished


def run_batch(
    manifest: str | Path,
    out: str | Path,
    options: RayOptions | None = None,
    show_progress: bool = True,
    progress_every_s: float = PROGRESS_EVERY_S,
) -> dict:
    """Run the manifest's unfinished entries on Ray (see the module's docstring); the batch summary
    (also written to ``OUT/summary.json`` and ``OUT/summary.md``). ``options`` None: RayOptions()."""
    options = RayOptions() if options is None else options
    out = Path(out).resolve()
    started = time.perf_counter()  # the batch's wall clock: Ray's start, every task, the summaries
    entries, finished = plan_batch(manifest, out)
    rows = {
        e.name: {**finished[e.name], "status": "done", "this_batch": False}
        if e.name in finished
        else {"name": e.name, "status": "queued"}
        for e in entries
    }
    todo = [e for e in entries if e.name not in finished]
    with ray_session(options if todo else None) as ray:
        if ray is not None:  # a GPU request no node can meet fails before anything is written
            gpus_per_task(ray, options.gpus_per_task)
        _write_summary(out, manifest, rows, started)
        if todo:
            specs = [
                RunSpec(
                    e.name,
                    str(entry_run_dir(out, e.name)),
                    run_entry,
                    {"entry": e, "out": str(out), "progress_every_s": progress_every_s},
                )
                for e in todo
            ]

            def record(o: Outcome) -> None:
                rows[o.spec.name] = (
                    {**o.result, "status": "done", "this_batch": True}
                    if o.status == "done"
                    else {"name": o.spec.name, "status": "failed", "error": o.error_text(), "this_batch": True}
                )
                _write_summary(out, manifest, rows, started)

            run_ray(specs, options, on_done=record, show_progress=show_progress)
    return _write_summary(out, manifest, rows, started)


def _write_summary(out: Path, manifest: str | Path, rows: dict[str, dict], started: float) -> dict:
    """Write the summary as it stands (atomically); ``wall_s``: seconds since this call of the batch began."""
    counts = {s: sum(r["status"] == s for r in rows.values()) for s in ("done", "failed", "queued")}
    wall_s = round(time.perf_counter() - started, 2)
    doc = {
        "manifest": str(Path(manifest).resolve()),
        "out": str(out),
        "counts": counts,
        "wall_s": wall_s,
        "rows": list(rows.values()),
    }
    write_json(out / SUMMARY_JSON, doc)
    ran = sum(bool(r.get("this_batch")) for r in rows.values())
    lines = [*summary_table(list(rows.values())), "", f"This batch ran {ran} of {len(rows)} entries in {wall_s:.1f} s."]
    write_text(out / SUMMARY_MD, "\n".join(lines) + "\n")
    return doc


def _cell(v, spec: str) -> str:
    if v is None:
        return "-"
    return format(v, spec) if isinstance(v, (int, float)) and not isinstance(v, bool) else str(v).replace("|", "\\|")


def summary_table(rows: list[dict]) -> list[str]:
    """The batch's Markdown table: one row per entry."""
    lines = [
        "| entry | scene | PSNR dB | SSIM | depth AbsRel | train s | GPU / device | status |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        status = r["status"]
        if status == "done" and not r.get("this_batch", True):
            status = "done (earlier batch)"
        elif status == "failed":
            status = f"failed: {r.get('error', '')}"
        device = r.get("device") and f"{r['device']} ({r.get('host', '?')})"
        lines.append(
            f"| {_cell(r['name'], '')} | {_cell(r.get('scene') and Path(r['scene']).name, '')} | "
            f"{_cell(r.get('psnr_db'), '.2f')} | {_cell(r.get('ssim'), '.3f')} | "
            f"{_cell(r.get('depth_abs_rel'), '.3f')} | {_cell(r.get('train_time_s'), '.1f')} | "
            f"{_cell(device, '')} | {_cell(status, '')} |"
        )
    return lines
