"""The benchmark runner: results file, the summary table, and areas kept across ``--only`` runs."""

import json

from cf2loc_jax.bench import __main__ as runner


def test_runner_writes_results_and_keeps_other_areas(tmp_path):
    old = {"areas": {"synthetic": {"full_size_all_cores": {"images_per_s_median": 31.5}}}}
    (tmp_path / "results.json").write_text(json.dumps(old))
    runner.main(["--quick", "--only", "kde", "--out", str(tmp_path)])
    results = json.loads((tmp_path / "results.json").read_text())
    assert results["areas"]["synthetic"] == old["areas"]["synthetic"]
    kde = results["areas"]["kde"]["results"]
    assert 0 < kde["top_k_batch1_median_ms"] and 0 < kde["mean_shift_batch1_median_ms"]
    md = (tmp_path / "RESULTS.md").read_text()
    assert "| synthetic | generator at 360x640, all cores | 31.5 images/s | >= 20 |" in md
    assert f"| kde | top-k pick, 64 particles | {kde['top_k_batch1_median_ms']:g} ms |" in md
    assert "| stage1 |" not in md  # areas that were not measured leave no rows
