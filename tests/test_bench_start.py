"""The command-start timing of the speed suite: the time to a PSNR read from a curve, and its table."""

from fastev.bench_start import cache_env, report_lines, time_to


def _curve(*points):
    return [{"start_s": s, "psnr_db": p} for s, p in points]


def test_time_to_is_the_first_point_at_or_above_the_target():
    curve = _curve((5.0, 20.0), (7.5, 30.0), (9.0, 29.0), (11.0, 31.0))
    assert time_to(curve, 30.0) == 7.5
    assert time_to(curve, 30.5) == 11.0
    assert time_to(curve, 32.0) is None and time_to([], 1.0) is None


def test_cache_env_points_both_kernel_caches_into_the_folder(tmp_path):
    env = cache_env(tmp_path)
    assert env["TI_OFFLINE_CACHE_FILE_PATH"] == str(tmp_path / "taichi")
    assert env["WARP_CACHE_PATH"] == str(tmp_path / "warp")


def test_report_names_both_modes_and_a_missed_target():
    def mode(ready, curve, prior):
        return {
            "ready_s": ready,
            "setup_parts_s": {"prior (load or compute)": prior, "scene": 0.1},
            "curve": curve,
            "start_to_target_s": time_to(curve, 30.0),
            "best_psnr_db": max(p["psnr_db"] for p in curve),
        }

    start = {
        "target_db": 30.0,
        "cold": mode(20.0, _curve((25.0, 29.0)), 12.0),
        "warm": mode(6.0, _curve((9.0, 30.2)), 0.3),
    }
    text = "\n".join(report_lines(start))
    assert "| launch to 30 dB, s | - | 9.0 |" in text
    assert "| of which prior (load or compute), s | 12.0 | 0.3 |" in text
    assert "| best PSNR on the curve, dB | 29.00 | 30.20 |" in text
    assert "The cold run did not reach 30 dB" in text
