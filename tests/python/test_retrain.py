"""Remote training with every service its own process (`wakeline retrain`): the trainer pulls
trials from storage over zenoh, publishes a model, and the running estimator swaps to it
without dropping a sample."""

import json
import os
import pathlib
import subprocess

ROOT = pathlib.Path(__file__).resolve().parents[2]
BIN = pathlib.Path(os.environ.get("WAKELINE_BIN_DIR", ROOT / "target" / "debug"))


def test_a_model_from_a_separate_trainer_process_is_swapped_in_without_loss(tmp_path):
    summary = tmp_path / "retrain.json"
    port = 23000 + os.getpid() % 2000
    run = subprocess.run(
        [str(BIN / "wakeline"), "retrain", "--trials", "2", "--repetitions", "3", "--live-repetitions", "2",
         "--rate", "3", "--epochs", "1", "--stride", "16", "--port", str(port), "--json", str(summary)],
        capture_output=True, text=True, timeout=900, env=dict(os.environ, RUST_LOG="warn"))
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    s = json.loads(summary.read_text())
    assert len(s["models"]) == 2, s["models"]
    assert s["models"][0]["estimates"] > 0 and s["models"][1]["estimates"] > 0
    assert s["swapped_while_streaming"]
    assert s["samples_dropped"] == 0
    assert s["pressure_unseen_here"] == 0
    assert s["estimates_in_order"]
    assert s["estimator_models_loaded"] == 1 and s["estimator_gaps"] == 0
    # One estimate per sample from the first full window to the end.
    assert s["estimates"] == s["pressure_samples"] - (s["first_estimate_seq"] - s["first_pressure_seq"])
