"""The evaluation's figures: the error CDF (with --compare) and recall vs DDIM steps vs latency."""

from __future__ import annotations

import json
import os

import cv2
import numpy as np
import pytest

from cf2loc_jax.evaluation import evaluate, figures, metrics, plots, predictions


def _main_exit(argv, capsys):
    with pytest.raises(SystemExit) as e:
        evaluate.main(argv)
    return e.value.code, capsys.readouterr().err.strip().splitlines()


def _png(path):
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert img is not None, path
    return img


def _has_colour(img_rgb: np.ndarray, colour, min_pixels: int = 50) -> bool:
    return int(np.all(img_rgb == np.array(colour, np.uint8), axis=-1).sum()) >= min_pixels


def test_cdf_staircase_is_monotone_reaches_one_and_equals_the_recalls():
    xy = np.array([0.3, 0.1, 1.0, 2.5, 0.1, 7.0, 0.5, 0.0, 1.0000001, 0.49])  # ties, on-threshold, beyond 3 m
    th = np.array([10.0, 30.0, 29.9, 180.0, 45.0, 0.0, 30.0, 90.0, 5.0, 31.0])
    rec = metrics.recalls(xy, th)
    x, y = plots.empirical_cdf(xy)
    assert np.all(np.diff(x) >= 0) and np.all(np.diff(y) >= 0)
    assert x[0] == 0.0 and y[0] == 0.0 and y[-1] == 1.0 and x[-1] == xy.max()
    for t in metrics.DISTANCE_THRESHOLDS_M:
        drawn = y[x <= t].max()  # the height of the drawn staircase at t (right-continuous)
        assert drawn == pytest.approx(rec[f"recall_le_{t:g}m"] / 100.0)
        assert plots.cdf_at(xy, t) == pytest.approx(rec[f"recall_le_{t:g}m"] / 100.0)
    assert plots.cdf_at(th, 30.0) == pytest.approx(0.6)  # 10, 30, 29.9, 0, 30, 5
    # Cut at 3 m the curve ends flat at F(3 m) = 0.9 (the 7 m error is off the figure), not at 1.
    tx, ty = plots.truncate(x, y, plots.CDF_MAX_XY_M)
    assert tx[-1] == plots.CDF_MAX_XY_M and ty[-1] == pytest.approx(0.9) and np.all(tx <= plots.CDF_MAX_XY_M)


def _rgb(path) -> np.ndarray:
    return cv2.cvtColor(_png(path), cv2.COLOR_BGR2RGB)


def _colour(hex_colour: str) -> np.ndarray:
    return np.array([int(hex_colour[i:i + 2], 16) for i in (1, 3, 5)], np.float64)


def _pixel_at(img: np.ndarray, ax, x: float, y: float) -> np.ndarray:
    """The PNG's pixel under data point ``(x, y)`` of ``ax`` (display coordinates grow upwards)."""
    px, py = ax.transData.transform((x, y))
    return img[int(img.shape[0] - py), int(px)].astype(np.float64)


def _near(pixel: np.ndarray, rgb: np.ndarray, tol: float = 12.0) -> bool:
    return float(np.abs(pixel - rgb).max()) <= tol


def _size(img: np.ndarray) -> tuple[int, int]:
    return img.shape[1], img.shape[0]


def test_line_chart_draws_each_series_and_its_band_where_the_data_are(tmp_path):
    x = np.arange(11.0)
    flat = plots.Series("flat", x, np.full(11, 30.0), lo=np.full(11, 20.0), hi=np.full(11, 40.0))
    rising = plots.Series("rising", x, 5.0 * x, style="s--", color=plots.PALETTE[2])
    fig = plots.line_chart(tmp_path / "c.png", [flat, rising], title="recall vs frame", x_label="frame index",
                           y_label="recall (%)", y_limits=(0.0, 100.0))
    img = _rgb(tmp_path / "c.png")
    assert _size(img) == plots.CHART_SIZE_PX and not (tmp_path / "c.png.tmp").exists()
    ax = fig.axes[0]
    flat_line, dashed = ax.lines
    assert flat_line.get_color() == plots.PALETTE[0] and len(ax.collections) == 1  # one band, the first's
    assert np.array_equal(dashed.get_xydata(), np.stack([x, 5.0 * x], -1))
    assert (dashed.get_linestyle(), dashed.get_marker()) == ("--", "s")
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["flat", "rising"]
    assert ax.get_ylim() == (0.0, 100.0)
    blue = _colour(plots.PALETTE[0])  # the first series' default colour
    assert _near(_pixel_at(img, ax, 5.0, 30.0), blue)  # on the line
    tint = 255.0 * (1 - plots.BAND_ALPHA) + blue * plots.BAND_ALPHA
    assert _near(_pixel_at(img, ax, 5.0, 36.0), tint) and _near(_pixel_at(img, ax, 3.0, 24.0), tint)  # in its band
    assert _near(_pixel_at(img, ax, 5.0, 45.0), np.full(3, 255.0))  # above the band: background
    assert _near(_pixel_at(img, ax, 9.0, 45.0), _colour(plots.PALETTE[2]))  # the marker of the other at (9, 45)
    with pytest.raises(ValueError, match="lo and hi"):
        plots.Series("half", x, x, lo=x)
    with pytest.raises(ValueError, match="length"):
        plots.Series("short", x, x[:-1])


def test_pngs_are_the_same_bytes_for_the_same_data(tmp_path):
    series = [plots.Series("a", [1, 2, 5], [3.0, 1.0, 2.0], style="o-")]
    for name in ("a.png", "b.png"):
        plots.line_chart(tmp_path / name, series, title="t", x_label="x (°)", y_label="y", x_log=True,
                         x_ticks=[1, 2, 5])
    data = (tmp_path / "a.png").read_bytes()
    assert data == (tmp_path / "b.png").read_bytes() and data.startswith(b"\x89PNG") and b"Matplotlib" not in data


def test_figures_draw_every_curve_at_the_expected_size(tmp_path):
    rng = np.random.default_rng(0)
    curves = [(f"c{i}", rng.exponential(1.0, 40), rng.uniform(0, 180, 40)) for i in range(3)]
    plots.error_cdf_figure(tmp_path / "cdf.png", curves, metrics.DISTANCE_THRESHOLDS_M, (30.0,))
    img = _rgb(tmp_path / "cdf.png")
    assert _size(img) == plots.CDF_SIZE_PX
    for i in range(3):
        assert _has_colour(img, _colour(plots.PALETTE[i]))
    assert not _has_colour(img, _colour(plots.PALETTE[3]), 1)  # no fourth curve
    # One known curve: F = 0 below 1 m, 1/2 from 1 m, 1 from 2 m; heading errors 60 and 120 deg.
    fig = plots.error_cdf_figure(tmp_path / "one.png", [("one", np.array([1.0, 2.0]), np.array([60.0, 120.0]))],
                                 metrics.DISTANCE_THRESHOLDS_M, (30.0,))
    img, blue = _rgb(tmp_path / "one.png"), _colour(plots.PALETTE[0])
    xy_ax, theta_ax = fig.axes[:2]
    assert _near(_pixel_at(img, xy_ax, 1.5, 0.5), blue) and not _near(_pixel_at(img, xy_ax, 0.5, 0.5), blue)
    assert _near(_pixel_at(img, theta_ax, 90.0, 0.5), blue) and not _near(_pixel_at(img, theta_ax, 150.0, 0.5), blue)
    assert xy_ax.lines[-1].get_xydata()[-1].tolist() == [plots.CDF_MAX_XY_M, 1.0]  # flat to the axis' end
    thresholds = [ln.get_xdata()[0] for ln in xy_ax.lines if ln.get_color() == plots.THRESHOLD_LINE]
    assert thresholds == list(metrics.DISTANCE_THRESHOLDS_M)
    assert "(°)" in theta_ax.get_xlabel() and [t.get_text() for t in theta_ax.get_xticklabels()][-1] == "180"
    sweep = {"batch_size": 4, "rows": [{"steps": s, "count": 6, "coarse": {k: 10.0 * s for k, _ in figures.SWEEP_RECALLS},
                                        "stage1_ms": 2.0 * s, "total_ms": 2.0 * s} for s in (1, 2, 5)]}
    fig = plots.steps_sweep_figure(tmp_path / "sweep.png", *figures.sweep_series(sweep))
    img = _rgb(tmp_path / "sweep.png")
    assert _size(img) == plots.SWEEP_SIZE_PX
    assert all(_has_colour(img, _colour(plots.PALETTE[i])) for i in range(len(figures.SWEEP_RECALLS)))
    assert _has_colour(img, _colour(plots.LATENCY))
    recall_ax, latency_ax = fig.axes
    assert [t.get_text() for t in recall_ax.get_xticklabels()] == ["1", "2", "5"]
    assert recall_ax.lines[0].get_xydata().tolist() == [[1, 10.0], [2, 20.0], [5, 50.0]]
    assert latency_ax.lines[0].get_xydata().tolist() == [[1, 2.0], [2, 4.0], [5, 10.0]]
    text = figures.write_steps_sweep(str(tmp_path), sweep)
    assert _size(_png(tmp_path / figures.SWEEP_FILE)) == plots.SWEEP_SIZE_PX
    table = [line for line in text.splitlines() if line.startswith("| ") and line[2].isdigit()]
    assert [line.split(" | ")[0] for line in table] == ["| 1", "| 2", "| 5"]
    assert "refined" not in text and f"]({figures.SWEEP_FILE})" in text


def test_sweep_row_recalls_follow_the_predictions():
    n = 4
    true = np.zeros((n, 3))
    res = np.full(n, 0.1)  # m per px
    coarse = np.array([[3.0, 0, 0], [8.0, 0, 0], [20.0, 0, 0], [4.0, 0, np.pi]])  # 0.3, 0.8, 2.0 m; 0.4 m but 180 deg
    fine = np.array([[1.0, 0, 0], [4.0, 0, 0], [9.0, 0, 0.1], [1.0, 0, 0]])
    p = predictions.Predictions(np.arange(n), coarse, true, res, coarse[:, None], coarse[:, None], np.ones((n, 1)),
                             np.ones((n, 1), bool), np.array([1.0, 2.0, 3.0, 10.0]), refined=fine[:, None],
                             score=np.zeros((n, 1)), final=fine, stage2_ms=np.array([1.0, 1.0, 1.0, 1.0]))
    row = figures.sweep_row(5, p)
    assert row["steps"] == 5 and row["count"] == n
    assert row["coarse"] == {"recall_le_0.5m": 50.0, "recall_le_1m": 75.0, "recall_le_1m_30deg": 50.0}
    assert row["refined"] == {"recall_le_0.5m": 75.0, "recall_le_1m": 100.0, "recall_le_1m_30deg": 100.0}
    assert row["stage1_ms"] == 2.5 and row["stage2_ms"] == 1.0 and row["total_ms"] == 3.5


def test_evaluate_writes_the_cdf_with_raymatching_and_the_steps_sweep(trained_run, trained_refiner, tiny_dataset,
                                                                      tmp_path, capsys):
    oracle = tmp_path / "oracle"
    evaluate.main(["--method", "raymatch_oracle", "--root", str(tiny_dataset), "--layout", "s3d", "--split", "test",
                   "--out", str(oracle), "--no-progress"])
    assert (oracle / figures.CDF_FILE).exists()  # every evaluation draws its own curves
    capsys.readouterr()
    out = tmp_path / "fine"
    run, config = trained_refiner[0], trained_run[1]  # the stage-1 config decides sampling and batches
    steps = config.diffusion.sample_steps
    evaluate.main(["--checkpoint", str(run), "--split", "test", "--out", str(out), "--no-progress",
                   "--compare", str(oracle), "--steps-sweep", f"{steps},1"])
    printed = capsys.readouterr().out
    assert _size(_png(out / figures.CDF_FILE)) == plots.CDF_SIZE_PX
    assert _size(_png(out / figures.SWEEP_FILE)) == plots.SWEEP_SIZE_PX
    results = (out / "results.md").read_text()
    assert results.startswith("# ") and f"]({figures.CDF_FILE})" in results and f"]({figures.SWEEP_FILE})" in results
    assert "## Error distribution" in printed and "## Recall vs DDIM steps" in printed
    summary = json.loads((out / "summary.json").read_text())
    oracle_summary = json.loads((oracle / "summary.json").read_text())
    # The CDF table: one row per curve, the recalls of each evaluation's own summary.
    for label, s in ((figures.LABELS["coarse"], summary["stage1"]), (figures.LABELS["refined"], summary["refined"]),
                     (figures.LABELS["raymatch_oracle"], oracle_summary["raymatch"])):
        row = next(line for line in results.splitlines() if line.startswith(f"| {label} |"))
        assert row.split(" | ")[3].startswith(f"{s['recall_le_1m']:.1f} ("), (label, row)
    # The sweep: one row per step count, sorted; at the run's own step count (same queries, same
    # initial noise) the recalls are the evaluation's; latency excludes the compilation.
    sweep = summary["steps_sweep"]
    assert [r["steps"] for r in sweep["rows"]] == sorted({steps, 1}) and sweep["batch_size"] == config.eval.batch_size
    own = next(r for r in sweep["rows"] if r["steps"] == steps)
    for k, _ in figures.SWEEP_RECALLS:
        assert own["coarse"][k] == pytest.approx(summary["stage1"][k])
        assert own["refined"][k] == pytest.approx(summary["refined"][k])
    for r in sweep["rows"]:
        assert r["count"] == summary["stage1"]["count"] and 0 < r["stage1_ms"] and 0 < r["stage2_ms"]
        assert r["total_ms"] >= r["stage1_ms"]
    table = [line for line in results.split("## Recall vs DDIM steps")[1].splitlines() if line[:3].strip("| ").isdigit()]
    assert len(table) == len(sweep["rows"])


def test_bad_figure_input_is_one_line_and_exit_2(trained_run, tiny_dataset, tmp_path, capsys):
    run, _, _ = trained_run
    base = ["--checkpoint", str(run), "--split", "test", "--out", str(tmp_path / "ev"), "--no-progress"]
    for bad in ("0,x", "0,4", "x", ","):
        code, err = _main_exit([*base, "--steps-sweep", bad], capsys)
        assert code == 2 and len(err) == 1 and "--steps-sweep" in err[0], (bad, err)
    empty = tmp_path / "empty"
    empty.mkdir()
    for folder, needle in ((empty, "no predictions.jsonl"), (tmp_path / "nope", "not a folder"),
                           (tmp_path / "ev", "own output folder")):
        if folder.name == "ev":
            folder.mkdir()
            (folder / figures.PREDICTIONS).write_text("")
        code, err = _main_exit([*base, "--compare", str(folder)], capsys)
        assert code == 2 and len(err) == 1 and str(folder) in err[0] and needle in err[0], err
    assert not (tmp_path / "ev" / "results.md").exists()  # refused before any work
    oracle = ["--method", "raymatch_oracle", "--root", str(tiny_dataset), "--layout", "s3d", "--split", "test",
              "--no-progress"]
    code, err = _main_exit([*oracle, "--out", str(tmp_path / "o"), "--steps-sweep", "1,2"], capsys)
    assert code == 2 and len(err) == 1 and "--steps-sweep" in err[0]
    code, err = _main_exit([*oracle, "--out", str(tmp_path / "o"), "--shuffle-photos"], capsys)
    assert code == 2 and len(err) == 1 and "--shuffle-photos" in err[0]
    # Curves on different queries are not compared; a damaged predictions.jsonl names its line.
    evaluate.main([*oracle, "--out", str(tmp_path / "all")])
    code, err = _main_exit([*oracle, "--out", str(tmp_path / "few"), "--max-queries", "2", "--compare",
                            str(tmp_path / "all")], capsys)
    assert code == 2 and len(err) == 1 and "predictions.jsonl" in err[0] and "missing" in err[0], err
    damaged = tmp_path / "damaged"
    damaged.mkdir()
    (damaged / figures.PREDICTIONS).write_text('{"scene": "a"}\nnot json\n')
    code, err = _main_exit([*oracle, "--out", str(tmp_path / "o2"), "--compare", str(damaged)], capsys)
    assert code == 2 and len(err) == 1 and "line 2: not JSON" in err[0], err


def test_a_folder_being_written_is_named_for_what_it_becomes():
    """--compare labels of a duplicated curve name the folder: the evaluation being written sits in
    its staging folder, which must not show up as '.part'."""
    from cf2loc_jax.core import files

    assert figures.folder_label(os.path.join("runs", "q", "eval_test", files.STAGING)) == "eval_test"
    assert figures.folder_label("runs/q/eval_test_k1/") == "eval_test_k1"
