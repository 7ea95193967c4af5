"""benchmarks/eventnerf_official.py end to end on a FAKE EventNeRF checkout: stand-in ddp_train_nerf.py and
ddp_test_nerf.py (written below) read the generated config, check the exported layout as EventNeRF's loader
would (346 x 260 events, >= 3 validation views, one events npz per split, cameras inside the unit sphere,
matplotlib's cm.get_cmap through the shim), log steps and write checkpoints and renders in the real code's
formats and places. The real code needs a CUDA GPU; this checks the export, config, shim, the stop at the
budget, the choice of checkpoints, the render collection and the scoring."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from error_support import input_error
from fastev.config import load_config
from fastev.errors import InputError, TrainingError
from fastev.evaluation.protocol import evaluate_images
from fastev.scene import GroundTruth, Scene, SceneMeta
from fastev.scene.camera import PinholeCamera
from fastev.scene.events import EventStream
from fastev.scene.trajectory import Trajectory, look_at

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import eventnerf_official  # noqa: E402
from eventnerf_official_layout import config_text, parse_config  # noqa: E402
from eventnerf_official_run import SHIM_DIR  # noqa: E402

W, H = 346, 260
ITER_TIME = 0.0625  # the fake's logged step time: sums exactly in binary
SAVE_EVERY = 4

# the loader's sensor line, as EventNeRF's data_loader_split.py has it
LOADER = "def load_event_data_split():\n    H, W = {h}, {w}\n"

TEMPLATE = """### INPUT
datadir = <absolute-path-to-code>/data/nerf
scene = lego
expname = nerf_lego_seed3
basedir = <absolute-path-to-code>/logs
winsize = 50
is_colored = True
event_threshold = 0.25
seed_offset = 3
### TRAINING
N_iters = 5000001
netwidth = 256
i_weights = 10000
"""

COMMON = '''
import os, sys, zipfile
from pathlib import Path

def config():
    """The config file's key = value lines, then --key value pairs of the command line (they win)."""
    argv = sys.argv[1:]
    cfg = {}
    path = argv[argv.index("--config") + 1]
    for line in open(path):
        if "=" in line and not line.lstrip().startswith("#"):
            k, v = line.split("=", 1)
            cfg[k.strip()] = v.strip()
    for k, v in zip(argv[::2], argv[1::2]):
        cfg[k[2:]] = v
    return cfg

def fail(msg):
    print("FAKE CHECK FAILED:", msg, flush=True)
    sys.exit(3)

def check_split(root, split, min_views=1):
    """What EventNeRF's loader needs of a split: poses, intrinsics, rgb names, exactly one events npz."""
    import numpy as np
    d = root / split
    poses = sorted((d / "pose").glob("*.txt"))
    if len(poses) < min_views:
        fail(f"{split}: {len(poses)} views")
    for sub, pattern in (("intrinsics", "*.txt"), ("rgb", "*.png")):
        if len(sorted((d / sub).glob(pattern))) != len(poses):
            fail(f"{split}: {sub} count")
    npz = sorted((d / "events").glob("*.npz"))
    if len(npz) != 1:
        fail(f"{split}: {len(npz)} events files")
    ev = np.load(npz[0])
    if ev["x"].max() >= 346 or ev["y"].max() >= 260:
        fail("events outside the hard-coded 346 x 260 sensor")
    for f in poses:
        if np.linalg.norm(np.loadtxt(f).reshape(4, 4)[:3, 3]) >= 1:
            fail(f"{f}: camera outside the unit sphere")
    return [p.stem for p in poses]
'''

FAKE_TRAIN = (
    COMMON
    + """
import subprocess, time
cfg = config()
exp = Path(cfg["basedir"]) / cfg["expname"]
if "--worker" not in sys.argv:  # as torch.multiprocessing.spawn: the training runs in a worker process
    if os.environ.get("FAKE_MODE") == "no_gpu":
        print("Using # gpus: 0", flush=True)
        sys.exit(0)
    import matplotlib.cm
    matplotlib.cm.get_cmap("jet")  # EventNeRF's utils.py: AttributeError on matplotlib >= 3.9 without the shim
    root = Path(cfg["datadir"]) / cfg["scene"]
    check_split(root, "train")
    check_split(root, "validation", 3)
    if cfg["i_print"] != "1" or cfg["world_size"] != "1":
        fail("i_print / world_size")
    (exp / "parent.pid").write_text(str(os.getpid()))
    sys.exit(subprocess.call([sys.executable, *sys.argv, "--worker", "1"]))
(exp / "worker.pid").write_text(str(os.getpid()))
(exp / "train_images.json").write_text("[]")
for step in range(int(cfg["N_iters"])):
    time.sleep(0.05)
    print(f"INFO root: {cfg['expname']} step: {step}  level_0/loss: 0.1 iter_time: {ITER_TIME:.6f}", flush=True)
    if step % int(cfg["i_weights"]) == 0 and step > 0:
        with zipfile.ZipFile(exp / f"model_{step:06d}.pth", "w") as z:
            z.writestr("archive/data.pkl", f"step {step}")
(exp / "finished").write_text("")
"""
)

FAKE_TEST = (
    COMMON
    + """
import numpy as np, cv2
cfg = config()
if cfg.get("is_cycled") != "True":
    fail("not cycled: the loader would drop the first views")
ckpt = Path(cfg["ckpt_path"])
if not zipfile.is_zipfile(ckpt) or not (Path(cfg["basedir"]) / cfg["expname"] / "train_images.json").is_file():
    fail("checkpoint / train_images.json")
step = int(ckpt.stem.split("_")[-1])
a = 1.0 / (1.0 + step / 4)  # a blend towards grey that thins out with the step
root = Path(cfg["datadir"]) / cfg["scene"]
for split in cfg["render_splits"].split(","):
    check_split(root, split)
    out = Path(cfg["basedir"]) / cfg["expname"] / f"render_{split}_{step:06d}"
    out.mkdir(exist_ok=True)
    for f in sorted((root / split / "rgb").glob("*.png")):
        gt = cv2.imread(str(f))[..., ::-1].astype(np.float64) / 255
        im = np.round(255 * ((1 - a) * gt + a * 0.5)).astype(np.uint8)
        cv2.imwrite(str(out / f.name), im[..., ::-1])
        cv2.imwrite(str(out / ("fg_depth_" + f.name)), 255 - im)  # a decoy beside it, as EventNeRF writes
"""
)


def _fake_checkout(root: Path, sensor=(W, H)) -> Path:
    root.mkdir(parents=True)
    (root / "data_loader_split.py").write_text(LOADER.format(w=sensor[0], h=sensor[1]))
    (root / "configs" / "nerf").mkdir(parents=True)
    (root / "configs" / "nerf" / "lego.txt").write_text(TEMPLATE)
    (root / "ddp_train_nerf.py").write_text(FAKE_TRAIN.replace("{ITER_TIME:.6f}", f"{ITER_TIME:.6f}"))
    (root / "ddp_test_nerf.py").write_text(FAKE_TEST)
    return root


def _scene(path: Path, views: int = 6, with_gt: bool = True) -> Path:
    """A 346 x 260 mono scene: 20 poses on a circle of radius 3 around the origin, random events, smooth
    ground-truth images that differ from view to view."""
    rng = np.random.default_rng(0)
    t = np.linspace(0.0, 1.0, 20)
    poses = np.stack([look_at(3 * np.array([np.cos(a), np.sin(a), 0.3]), np.zeros(3)) for a in t * np.pi])
    traj = Trajectory(t, poses, source="test")
    n = 3000
    events = EventStream.from_arrays(
        rng.integers(0, W, n).astype(np.int16),
        rng.integers(0, H, n).astype(np.int16),
        np.sort(rng.uniform(0.001, 1.0, n)),
        rng.choice(np.array([-1, 1], np.int8), n),
        width=W,
        height=H,
    )
    gt = None
    if with_gt:
        vt = np.linspace(0.0, 1.0, views)
        yy, xx = np.mgrid[0:H, 0:W] / np.array([H, W])[:, None, None]
        img = np.stack([0.5 + 0.4 * np.sin(2 * np.pi * (xx * (1 + k) + yy * (2 - k / 3))) for k in range(views)])
        gt = GroundTruth(times=vt, poses=traj.interpolate(vt), intensity=img.astype(np.float32))
    scene = Scene(
        events,
        PinholeCamera(300.0, 300.0, 172.5, 129.5, W, H),
        traj,
        SceneMeta(name="tiny", contrast_threshold=0.3, aabb=(-1, -1, -1, 1, 1, 1)),
        gt,
    )
    scene.save(path)
    return path


def _running(pid: int, wait_s: float = 5.0) -> bool:
    """Whether process ``pid`` still runs (a zombie waiting for its reaper does not), after up to ``wait_s``."""
    t_end = time.monotonic() + wait_s
    while True:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except FileNotFoundError:
            return False
        if state in "ZX" or time.monotonic() > t_end:
            return state not in "ZX"
        time.sleep(0.05)


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    return _scene(tmp_path_factory.mktemp("official") / "tiny")


ARGS = ["--budget-s", "1.0", "--checkpoint-every-s", "0.5", "--save-every", str(SAVE_EVERY), "--poses-count", "20"]
OVERRIDES = ["bench.curve_views=2", "bench.eval_views=3", "train.window.max_frames=5", "eval.lpips=off"]


def test_official_run_end_to_end(scene, tmp_path):
    """Export, layout, config, the stop at 1 s of the fake's step clock (16 steps of 0.0625 s), the
    checkpoints before 0.5 s and 1 s, their renders of the right views, and fastev's scores of them."""
    checkout = _fake_checkout(tmp_path / "EventNeRF")
    out = tmp_path / "out"
    argv = ["--eventnerf", str(checkout), "--scene", str(scene), "--out", str(out), *ARGS, *OVERRIDES]
    assert eventnerf_official.main(argv) == 0
    r = json.loads((out / "official.json").read_text())
    exp = out / "logs" / "official"

    # the config: the template with this run's keys, its other lines kept
    cfg = parse_config((out / "eventnerf.txt").read_text())
    assert cfg["datadir"] == str(out / "data") and cfg["scene"] == "tiny" and cfg["expname"] == "official"
    assert (cfg["winsize"], cfg["is_colored"], cfg["event_threshold"], cfg["seed_offset"]) == ("5", "False", "0.3", "5")
    assert (cfg["i_weights"], cfg["i_print"], cfg["world_size"], cfg["netwidth"]) == ("4", "1", "1", "256")
    assert cfg["N_iters"] == "5000001"

    # the layout: cameras in the unit sphere, the views fastev bench scores
    data = out / "data" / "tiny"
    assert r["curve_views"] == [0, 5] and r["eval_views"] == [0, 1, 2]
    assert sorted(f.name for f in (data / "curve" / "rgb").iterdir()) == ["000000.png", "000005.png"]
    assert len(list((data / "validation" / "pose").iterdir())) == 6
    centres = [np.loadtxt(f).reshape(4, 4)[:3, 3] for f in (data / "train" / "pose").iterdir()]
    assert 0.5 < max(np.linalg.norm(centres, axis=1)) <= 1 / 1.1 + 1e-9  # NeRF++'s 1.1 margin

    # stopped at the budget: step 15 ends the 16th step of 0.0625 s, before step 16's checkpoint
    assert r["stopped_at_budget"] and not (exp / "finished").exists()
    for name in ("parent.pid", "worker.pid"):  # the whole process group is gone
        assert not _running(int((exp / name).read_text()))
    assert r["steps_logged"] == 16 and r["ms_per_step"] == pytest.approx(1e3 * ITER_TIME)
    # checkpoints at steps 4, 8, 12: the last before 0.5 s is step 4 (0.3125 s), before 1 s step 12
    assert [p["step"] for p in r["curve"]] == [4, 12]
    assert [p["train_s"] for p in r["curve"]] == [5 * ITER_TIME, 13 * ITER_TIME]
    assert r["final"]["step"] == 12
    assert not (exp / "model_000008.pth").exists() and (exp / "model_000012.pth").exists()
    assert 0 < r["curve"][0]["wall_s"] < r["curve"][1]["wall_s"]

    # the scores: the fake's blend of the 8-bit ground truth with grey, scored with fastev's protocol
    gt = Scene.load(scene).gt.intensity

    def expected(step, views, cfg):
        a = 1.0 / (1.0 + step / 4)
        g8 = np.round(255 * gt[views]) / 255
        pred = np.round(255 * ((1 - a) * g8 + a * 0.5)) / 255
        return evaluate_images(pred, gt[views], cfg)[0]["eventnerf"]

    curve_cfg = {**load_config([], [])["eval"], "fit_gamma": 2.2, "fit_eps": 0.1, "also_log_variant": False}
    curve_cfg["lpips"] = "off"
    for p in r["curve"]:
        e = expected(p["step"], [0, 5], curve_cfg)
        assert p["psnr_db"] == pytest.approx(e["psnr_db"], abs=1e-6) and p["ssim"] == pytest.approx(e["ssim"])
    assert r["curve"][1]["psnr_db"] > r["curve"][0]["psnr_db"] + 1
    final = expected(12, [0, 1, 2], {**curve_cfg, "also_log_variant": True, "log_variant_eps": 1e-3})
    assert r["final"]["psnr_db"] == pytest.approx(final["psnr_db"], abs=1e-6)
    assert r["final"]["psnr_log_db"] is not None
    md = (out / "official.md").read_text()
    assert "| 12 | 0.8 |" in md and f"{final['psnr_db']:.2f}" in md


def test_dry_run_prints_the_commands_and_writes_nothing(scene, tmp_path, capsys):
    checkout = _fake_checkout(tmp_path / "EventNeRF")
    out = tmp_path / "out"
    argv = ["--eventnerf", str(checkout), "--scene", str(scene), "--out", str(out), *ARGS, *OVERRIDES, "--dry-run"]
    assert eventnerf_official.main(argv) == 0
    text = capsys.readouterr().out
    assert not out.exists()
    assert f"fastev convert {scene} {out / 'data' / 'tiny'} --to eventnerf --poses-count 20" in text
    assert f"ddp_train_nerf.py --config {out / 'eventnerf.txt'}" in text
    assert "--render_splits curve,eval --is_cycled True" in text and str(SHIM_DIR) in text
    assert "split curve = ground-truth views [0, 5], split eval = views [0, 1, 2]" in text
    assert "#      i_weights = 4" in text


def test_refusals(scene, tmp_path):
    out = tmp_path / "out"
    other = _fake_checkout(tmp_path / "VGA", sensor=(640, 480))
    with pytest.raises(InputError, match=r"640 x 480 pixels.*data_loader_split.py hard-codes"):
        eventnerf_official.main(["--eventnerf", str(other), "--scene", str(scene), "--out", str(out), *ARGS])
    checkout = _fake_checkout(tmp_path / "EventNeRF")
    bare = _scene(tmp_path / "bare", with_gt=False)
    with input_error("gt.npz", where_ends="bare"):
        eventnerf_official.main(["--eventnerf", str(checkout), "--scene", str(bare), "--out", str(out), *ARGS])
    with input_error("--poses-count") as e:  # 20 poses, EventNeRF's window of 50
        eventnerf_official.main(["--eventnerf", str(checkout), "--scene", str(scene), "--out", str(out), *ARGS])
    assert "51" in e.value.expected  # the poses it needs: more than 1 + winsize
    assert not out.exists()


def test_no_gpu_is_an_error_not_an_empty_result(scene, tmp_path, monkeypatch):
    """Without CUDA, EventNeRF's training spawns no worker and exits 0: no step logged is an error."""
    checkout = _fake_checkout(tmp_path / "EventNeRF")
    monkeypatch.setenv("FAKE_MODE", "no_gpu")
    argv = ["--eventnerf", str(checkout), "--scene", str(scene), "--out", str(tmp_path / "out"), *ARGS, *OVERRIDES]
    with pytest.raises(TrainingError, match="logged no training step"):
        eventnerf_official.main(argv)


def test_shim_gives_get_cmap_and_runs_the_hidden_sitecustomize(tmp_path):
    other = tmp_path / "other"
    other.mkdir()
    (other / "sitecustomize.py").write_text("import os\nos.environ['HIDDEN_SITECUSTOMIZE_RAN'] = '1'\n")
    code = (
        "import os, matplotlib.cm as cm; "
        "print(cm.get_cmap('jet').N, cm.get_cmap('jet', 8).N, os.environ.get('HIDDEN_SITECUSTOMIZE_RAN'))"
    )
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(SHIM_DIR), str(other)])}
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert r.stdout.split() == ["256", "8", "1"]


def test_config_text_replaces_every_occurrence_and_appends_the_rest():
    text = config_text("a = 1\n# b = 2\nb : 3\na=4\nd = 5\n", {"a": 9, "b": True, "c": "x"})
    assert parse_config(text) == {"a": "9", "b": "True", "d": "5", "c": "x"}
    assert text.splitlines()[:5] == ["a = 9", "# b = 2", "b : True", "a=9", "d = 5"]
