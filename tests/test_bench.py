"""The benchmark runner: results file, the summary table, and areas kept across ``--only`` runs."""

import json

import pytest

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


def _quick(area, tmp_path, monkeypatch):
    """``bin/bench --quick --only AREA`` into ``tmp_path`` without the official side; its results and RESULTS.md."""
    monkeypatch.delenv("CF2LOC_OFFICIAL", raising=False)
    runner.main(["--quick", "--only", area, "--out", str(tmp_path)])
    results = json.loads((tmp_path / "results.json").read_text())["areas"][area]
    assert "error" not in results, results.get("error")
    return results["results"], (tmp_path / "RESULTS.md").read_text()


def test_throughput_quick_reports_rate_peak_and_memory(tmp_path, monkeypatch):
    res, md = _quick("throughput", tmp_path, monkeypatch)
    ours = res["ours"]
    assert sorted(ours) == ["1", "2"] and res["official"].startswith("not measured")
    for b, e in ours.items():
        assert e["batch"] == int(b) and e["repeats"] >= 1
        assert abs(e["queries_per_s"] - e["batch"] / (e["median_ms"] / 1e3)) < 1e-2 * e["queries_per_s"]
        assert e["peak_rss_mb"] >= e["peak_rss_mb_after_compile"] >= e["peak_rss_mb_before_query"] > 0
        assert e["xla"]["argument_size_mb"] > 0
    # a batch of 2 queries holds twice the inputs: its program's arguments are larger
    assert ours["2"]["xla"]["argument_size_mb"] > ours["1"]["xla"]["argument_size_mb"]
    best = max(ours.values(), key=lambda e: e["queries_per_s"])
    assert res["peak"] == {"batch": best["batch"], "queries_per_s": best["queries_per_s"]}
    assert f"| throughput | queries/s, ours, batch 1 | {ours['1']['queries_per_s']:g} q/s |" in md


def test_compile_quick_warm_run_reads_the_cache(tmp_path, monkeypatch):
    res, md = _quick("compile", tmp_path, monkeypatch)
    syn = res["synthetic"]
    cold, warm = syn["cold"], syn["warm"]
    assert "official" not in res  # --quick: the synthetic size only
    assert cold["cache_hits"] == 0 and warm["cache_hits"] >= 1 and cold["cache_files"] >= 1
    assert cold["programs"] == warm["programs"] >= 1
    assert cold["largest_compile"]["program"] == "jit(localize_two_stage)"
    assert syn["same_pose"] and cold["pose"] == warm["pose"]
    assert cold["wall_s"] > cold["xla_compile_s"] > 0 and res["import_s"] > 0
    assert "| compile | localize, synthetic size, cold cache |" in md


def test_compile_log_parsing():
    from cf2loc_jax.bench import compile as bench_compile

    log = ("WARNING:jax._src.dispatch:Finished tracing jit(f) for jit in 0.5 sec\n"
           "WARNING:jax._src.interpreters.pxla:Finished jaxpr to MLIR module conversion jit(f) in 0.25 sec\n"
           "WARNING:jax._src.dispatch:Finished XLA compilation of jit(f) in 2.5 sec\n"
           "WARNING:jax._src.compiler:Persistent compilation cache hit for 'jit_g' with key 'k'\n"
           "WARNING:jax._src.dispatch:Finished XLA compilation of jit(g) in 1e-2 sec\n")
    out = bench_compile.parse_log(log)
    assert out == {"xla_compile_s": 2.51, "programs": 2, "largest_compile": {"program": "jit(f)", "s": 2.5},
                   "lowering_s": 0.25, "tracing_s": 0.5, "cache_hits": 1}


@pytest.mark.slow
def test_train_step_quick_frozen_backbone_has_no_backward(tmp_path, monkeypatch):
    res, md = _quick("train_step", tmp_path, monkeypatch)
    assert res["step"]["ours"]["median_ms"] > 0 and res["step"]["official"].startswith("not measured")
    c = res["costs"]
    gf = {k: c[k]["gflops"] for k in ("unfrozen", "frozen", "loss_forward", "backbone_forward")}
    # training the backbone adds its backward; freezing it leaves forward + the trained part's backward
    assert gf["unfrozen"] > gf["frozen"] > gf["loss_forward"] > gf["backbone_forward"] > 0
    assert c["unfrozen"]["temp_size_mb"] > c["frozen"]["temp_size_mb"]
    assert c["frozen_backbone"]["no_backward_pass"] is True
    assert "| train_step | step GFLOP, frozen ViT |" in md
