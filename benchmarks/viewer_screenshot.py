"""A screenshot of the web viewer while a model trains: `fastev train SCENE --viewer` in a child process,
the page opened in headless Chromium (Playwright) once training has passed a step, and saved as a PNG.

    python benchmarks/viewer_screenshot.py SCENE --out viewer.png [--at-step 300] [--chromium PATH]
        [--preset NAME ...] [KEY=VALUE ...]

Needs the extra fastev[viewer], `pip install playwright` and a Chromium (`apt install chromium`, or
`playwright install chromium`). The run folder is a temporary one; the training's own output is shown.
"""

from __future__ import annotations

import argparse
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BROWSER_ARGS = ["--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-background-networking"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _step(run: Path) -> int:
    """The newest step that the run's log.jsonl records (0 before its first line)."""
    log = run / "log.jsonl"
    if not log.exists():
        return 0
    steps = re.findall(r'"step": (\d+)', log.read_text())
    return int(steps[-1]) if steps else 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scene", type=Path)
    p.add_argument("--out", type=Path, required=True, help="the PNG to write")
    p.add_argument("--at-step", type=int, default=300, help="the training step after which the page is shot")
    p.add_argument("--chromium", default=shutil.which("chromium") or shutil.which("chromium-browser"))
    p.add_argument("--timeout-s", type=float, default=900.0)
    p.add_argument("--preset", action="append", default=[], metavar="NAME")
    p.add_argument("overrides", nargs="*", metavar="KEY=VALUE")
    a = p.parse_args(argv)
    from playwright.sync_api import sync_playwright

    port = _free_port()
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "run"
        cmd = [sys.executable, "-m", "fastev", "train", str(a.scene), "--out", str(run), "--viewer"]
        cmd += ["--viewer-port", str(port), "--quiet", *sum((["--preset", n] for n in a.preset), []), *a.overrides]
        train = subprocess.Popen(cmd)
        try:
            deadline = time.time() + a.timeout_s
            while _step(run) < a.at_step:
                if train.poll() is not None:
                    raise SystemExit(f"training ended (status {train.returncode}) before step {a.at_step}")
                if time.time() > deadline:
                    raise SystemExit(f"training did not reach step {a.at_step} within {a.timeout_s:.0f} s")
                time.sleep(1.0)
            with sync_playwright() as pw:
                browser = pw.chromium.launch(executable_path=a.chromium, headless=True, args=BROWSER_ARGS)
                page = browser.new_page(viewport={"width": 1200, "height": 720})
                page.goto(f"http://127.0.0.1:{port}", wait_until="load")
                page.locator("canvas").first.wait_for(timeout=60000)
                page.get_by_text("Connected").first.wait_for(timeout=60000)
                time.sleep(8.0)  # the loading screen fades, then a full-size view arrives between steps
                # the page's notices (a headless browser's "software WebGL"), not the viewer's own panels
                for close in page.locator(".mantine-Notification-closeButton").all():
                    close.click()
                time.sleep(1.0)
                a.out.parent.mkdir(parents=True, exist_ok=True)
                page.screenshot(path=str(a.out))
                browser.close()
            print(f"wrote {a.out} at training step {_step(run)}")
        finally:
            train.terminate()
            train.wait(timeout=60)
    return 0


if __name__ == "__main__":
    sys.exit(main())
