"""Router, segmenter, evaluator and replayer as separate processes on loopback, as on several hosts."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

from vmci_services.cli import main as vmci
from vmci_services.transport.zenoh_config import free_loopback_endpoint, wait_listening
from vmci_stream.evaluation.demos import evaluate_demo
from vmci_stream.evaluation.scoring import inner


def stop(process: subprocess.Popen[str]) -> int:
    if process.poll() is None:
        process.send_signal(signal.SIGTERM)
    try:
        return process.wait(timeout=15)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()
        raise


def test_router_segmenter_evaluator_and_replayer_as_separate_processes(dataset_dir: Path, tmp_path: Path) -> None:
    tsv = dataset_dir / "subject2_run3.tsv"
    recording = tmp_path / "demo.mcap"
    assert vmci(["import", str(tsv), "-o", str(recording)]) == 0
    router_endpoint = free_loopback_endpoint()
    client = ["--mode", "client", "--connect", router_endpoint]
    vmci_command = [sys.executable, "-m", "vmci_services.cli"]
    output = tmp_path / "reports"
    started: list[subprocess.Popen[str]] = []

    def start(command: list[str]) -> subprocess.Popen[str]:
        process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        started.append(process)
        return process

    try:
        router = start([*vmci_command, "router", "--listen", router_endpoint])
        wait_listening(router_endpoint, 30)
        serve = start([*vmci_command, "serve", "--unpaced-rig", "*", *client])  # the replay runs --max
        evaluator = start([sys.executable, "-m", "vmci_services.programs.evaluator", *client, "--demos", "1",
                           "--output", str(output), "--timeout", "90"])
        replay = subprocess.run([*vmci_command, "replay", str(recording), "--max", *client,
                                 "--wait-for", "frames", "labels", "--wait", "60"],
                                capture_output=True, text=True, timeout=120)
        assert replay.returncode == 0, replay.stdout + replay.stderr
        assert "replayed 457 frames of rig1" in replay.stdout
        evaluator_out, _ = evaluator.communicate(timeout=90)
        assert evaluator.returncode == 0, evaluator_out
        assert stop(serve) == 0 and stop(router) == 0
    finally:
        for process in started:
            if process.poll() is None:
                process.kill()
                process.wait()
    summary = json.loads((output / "summary.json").read_text())
    (report,) = summary["reports"]
    offline = evaluate_demo(tsv)  # what `vmci evaluate` (online) says about the same TSV
    assert report["detected"] == inner(offline.change_points)
    assert report["truth"] == inner(offline.truth)
    assert report["score"]["f1"] == offline.score.f1 and report["score"]["tp"] == offline.score.tp
    assert report["demo"] == "subject2_run3" and report["missing_sequences"] == 0
    assert Path(report["plot"]).is_file()
