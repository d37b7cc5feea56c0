"""benchmarks/ablate_frames.py from nothing on the tiny config (small_sizes), then `sfcli demo` reusing its upstream
stages."""
import json
import subprocess
import sys

from conftest import REPO, TINY_TOML, one_line_error, sfcli, small_sizes
from pipelines.core.config import config_to_toml, load_config


def test_ablation_runs_from_nothing_and_the_demo_reuses_its_upstream(tmp_path):
    w, out = tmp_path / "w", tmp_path / "w" / "ablation.json"
    config = tmp_path / "small.toml"  # tiny.toml's world and trainings on small_sizes (phase 2 of T = 16 included)
    config.write_text(config_to_toml(small_sizes(load_config(TINY_TOML))))
    cmd = [sys.executable, str(REPO / "benchmarks" / "ablate_frames.py"), "--workdir", str(w), "--out", str(out),
           "--config", str(config), "--frames", "0", "1", "--draws", "5", "--quiet"]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
    assert res.returncode == 0, res.stderr[-3000:]
    doc = json.loads(out.read_text())
    keys = {"frames", "stereo", "seed", "mean_ap", "nd_score", "trans_err", "vel_err", "orient_err", "steps", "wall_s"}
    assert [r["frames"] for r in doc["rows"]] == [0, 1] and all(keys <= set(r) for r in doc["rows"])
    from pipelines.core.precision import cpu_capability
    assert doc["machine"]["cpu_capability"] == cpu_capability()  # which CPU class gave the figures
    prov = doc["provenance"]  # benchmarks/common.py: which code, CPU, precision and command gave them
    assert prov["cpu_capability"] == cpu_capability() and prov["precision"] == "float32"
    assert prov["argv"][1:3] == ["--workdir", str(w)] and len(prov["commit"]) == 40
    assert all(r["steps"] == 20 and r["stereo"] is True and r["wall_s"] > 0 for r in doc["rows"])
    for r in doc["rows"]:  # the bootstrap's full-split value is sfcli eval's own number
        summary = json.loads((w / "ablation" / f"eval-T{r['frames']}-seed0" / "metrics_summary.json").read_text())
        assert r["interval"]["mean_ap"]["value"] == summary["mean_ap"] == r["mean_ap"]
        assert r["orient_err"] == summary["tp_errors"]["orient_err"]
    assert list(doc["vs_frames_0"]) == ["T1-seed0"] and doc["held_out"]["scenes"] == 1
    assert {"mono", "mono+stereo"} == set(doc["depth"]) and "20-40 m" in doc["depth"]["mono"]
    assert "| T | seed |" in res.stdout and 0 < doc["upstream_wall_s"] < doc["wall_s"]

    demo = sfcli("demo", str(w), "--config", str(config))
    assert demo.returncode == 0, demo.stderr[-3000:]
    assert demo.stderr.count("complete, reusing it") == 4  # synth, ingest, encoder, features
    assert (w / "fusion.pt").is_file() and (w / "eval" / "metrics_summary.json").is_file()


def test_demo_refuses_a_recipe_it_does_not_ship_and_two_recipes(tmp_path):
    unknown = sfcli("demo", str(tmp_path), "--recipe", "forever")
    assert unknown.returncode == 2 and "forever" in unknown.stderr and "long" in unknown.stderr
    both = one_line_error(sfcli("demo", str(tmp_path), "--recipe", "long", "--config",
                                str(REPO / "configs" / "tiny.toml")), "not both")
    assert "--recipe or --config" in both and not (tmp_path / "data").exists()  # refused before any stage ran
