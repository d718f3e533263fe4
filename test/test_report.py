"""report.json / report.md writer and the trajectory plot."""

import json
import math

import numpy as np
import pytest

from lapnav.report import (
    NA,
    REPORT_KEYS,
    ReportError,
    make_report,
    plot_trajectory,
    read_report,
    render_markdown,
    runtime_summary,
    validate_report,
    write_report,
)

CONTRACT = {
    "depth": {"abs_rel", "sq_rel", "rmse_mm", "rmse_log", "delta1", "delta2", "delta3", "density", "frames"},
    "trajectory": {"ate_mm", "rte_mm", "rre_deg", "frames", "tracked_frames", "length_mm"},
    "reconstruction": {"rmse_mm", "points", "gt_points", "median_mm", "outlier_ratio_2mm"},
    "localization": {
        "queries",
        "success_rate",
        "trans_err_mm_mean",
        "rot_err_deg_mean",
        "recall_2mm_1.5deg",
        "retrieved_n",
    },
    "runtime_ms": {"rectify", "depth", "fusion", "localize_coarse", "localize_fine", "localize", "frame_total"},
}


def full_report():
    from lapnav.geometry import make_T
    from lapnav.metrics import localization_errors, trajectory_errors

    gt = np.array([make_T(t=[0.001 * i, 0.0005 * i**1.5, 0.0001 * i * i]) for i in range(10)])
    traj = trajectory_errors(gt, gt)
    loc = localization_errors([gt[0], None], gt[:2], np.eye(4), retrieved_n=np.int64(5))
    depth = {
        "abs_rel": np.float32(0.029),
        "sq_rel": 0.124,
        "rmse_mm": 2.959,
        "rmse_log": 0.042,
        "delta1": 1.0,
        "delta2": 1.0,
        "delta3": 1.0,
        "density": 0.91,
        "frames": np.int64(280),
    }
    rec = {
        "rmse_mm": 1.027,
        "points": 760000,
        "gt_points": 1080000,
        "median_mm": 0.2,
        "outlier_ratio_2mm": 0.004,
        "extra_key": [1, 2],
    }
    return make_report(
        depth=depth,
        trajectory=traj,
        reconstruction=rec,
        localization=loc,
        runtime_ms={"depth": 50.19, "fusion": float("nan")},
        config={"depth": {"model": "hsm"}},
    )


def test_report_keys_are_the_contract():
    assert {k: set(v) for k, v in REPORT_KEYS.items() if v is not None} == CONTRACT
    assert set(REPORT_KEYS) == set(CONTRACT) | {"config"}


def test_round_trip_and_strict_json(tmp_path):
    rep = full_report()
    assert write_report(tmp_path, rep, images=["trajectory.png"]) == tmp_path / "report.json"
    text = (tmp_path / "report.json").read_text()
    json.loads(text, parse_constant=lambda c: pytest.fail(f"non-strict JSON constant {c}"))
    back = read_report(tmp_path)
    assert back["depth"]["abs_rel"] == pytest.approx(0.029) and back["depth"]["frames"] == 280
    assert back["localization"]["retrieved_n"] == 5 and back["localization"]["trans_err_mm"][1] is None
    assert back["runtime_ms"]["fusion"] is None and back["runtime_ms"]["depth"] == 50.19
    assert back["reconstruction"]["extra_key"] == [1, 2]
    assert back["config"] == {"depth": {"model": "hsm"}}
    assert back["trajectory"]["frames"] == 10 and len(back["trajectory"]["T_world_map"]) == 4
    assert not list(tmp_path.glob("*.tmp")) and not list(tmp_path.glob(".*"))


def test_missing_keys_are_errors(tmp_path):
    for sec in REPORT_KEYS:
        rep = full_report()
        del rep[sec]
        with pytest.raises(ReportError, match=sec):
            write_report(tmp_path, rep)
    for sec, keys in CONTRACT.items():
        for key in keys:
            rep = full_report()
            del rep[sec][key]
            with pytest.raises(ReportError, match=key):
                validate_report(rep)
    rep = full_report()
    rep["runtime_ms"] = None
    with pytest.raises(ReportError):
        validate_report(rep)
    rep = full_report()
    rep["depth"] = [1, 2]
    with pytest.raises(ReportError):
        validate_report(rep)
    assert not (tmp_path / "report.json").exists()


def test_markdown_tables(tmp_path):
    write_report(tmp_path, full_report())
    md = (tmp_path / "report.md").read_text()
    for header in (
        "| Abs Rel | Sq Rel | RMSE (mm) | RMSE log | δ<1.25 | δ<1.25² | δ<1.25³ |",
        "| ATE (mm) | RTE (mm) | RRE (deg) |",
        "| SL-Points (10⁶) | SR-Points (10⁶) | RMSE (mm) |",
        "| Trans err (mm) | Rot err (°) | Recall@(2.0 mm, 1.5°) |",
        "| Stage | ms |",
    ):
        assert header.strip("|").strip() in md, header
    assert "| 0.029 | 0.124 | 2.959 | 0.042 | 1.000 | 1.000 | 1.000 |" in md
    assert "| 1.08 | 0.76 | 1.027 |" in md
    assert "| depth | 50.19 |" in md and "| fusion | – |" in md
    assert NA not in md


def test_null_sections(tmp_path):
    rep = make_report(config={"a": 1})
    validate_report(rep)
    write_report(tmp_path, rep)
    back = read_report(tmp_path)
    assert all(back[s] is None for s in ("depth", "trajectory", "reconstruction", "localization"))
    assert render_markdown(back).count(NA) == 4


def test_runtime_summary():
    rt = runtime_summary({"depth": [10, 20, 30], "frame_total": [40.0], "custom_stage": [1, 3]})
    assert rt["depth"] == 20 and rt["depth_n"] == 3 and rt["frame_total"] == 40
    assert rt["rectify"] is None and rt["custom_stage"] == 2
    assert set(CONTRACT["runtime_ms"]) <= set(rt)


def test_plot_trajectory(tmp_path):
    t = np.linspace(0, 1, 50)
    gt = np.c_[0.02 * np.cos(3 * t), 0.02 * np.sin(3 * t), 0.01 * t]
    est = gt + 0.0005
    est[10:13] = np.nan
    out = tmp_path / "plots" / "trajectory.png"
    plot_trajectory(out, est, gt, "test", query_est=[[0.0, 0, 0], [np.nan] * 3], query_gt=[[0.001, 0, 0]] * 2)
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10000
    import matplotlib.image as mpimg

    img = mpimg.imread(out)
    assert img.shape[0] == 500 and img.shape[1] == 1100
    assert math.isclose(float(img[..., :3].std()), 0.0) is False
    plot_trajectory(tmp_path / "nogt.png", est, None, "no ground truth")  # map-frame path only
    assert (tmp_path / "nogt.png").stat().st_size > 5000


def test_keys_match_contract_document():
    """REPORT_KEYS equal the key lists of CONTRACT.md §4 (when the shared contract is on this machine)."""
    import re
    from pathlib import Path

    doc = Path(__file__).resolve().parents[2] / "shared" / "CONTRACT.md"
    if not doc.is_file():
        pytest.skip(f"{doc} not found")
    text = doc.read_text(encoding="utf-8").split("## 4.", 1)[1]
    found = {
        m.group(1): set(re.findall(r'"([^"]+)"', m.group(2))) for m in re.finditer(r'"(\w+)":\s*\{([^}]*)\}', text)
    }
    for sec, keys in CONTRACT.items():
        assert found[sec] == keys, sec
    from lapnav.report import OPTIONAL_KEYS

    assert found["live"] == set(OPTIONAL_KEYS["live"])
    assert "config" in found
