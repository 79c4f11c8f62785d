"""The console script as a user runs it: exit codes, one-line errors, no tracebacks."""

import subprocess
import sys
from pathlib import Path

import pytest

VITRUDE = str(Path(sys.executable).with_name("vitrude"))


def run(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([VITRUDE, *args], capture_output=True, text=True, cwd=cwd, timeout=300)


def test_help_lists_commands_and_imports_nothing_heavy():
    result = run("--help")
    assert result.returncode == 0
    assert "simulate" in result.stdout and "bag-info" in result.stdout
    probe = subprocess.run(
        [
            sys.executable,
            "-c",
            "import sys, vitrude.cli; print(sorted({'gtsam','cv2','sklearn','rosbags','matplotlib'} & set(sys.modules)))",
        ],
        capture_output=True,
        text=True,
    )
    assert probe.stdout.strip() == "[]"


def test_simulate_then_bag_info(tmp_path):
    out = tmp_path / "run"
    result = run(
        "--quiet",
        "simulate",
        "--scene",
        "tiny",
        "--duration-s",
        "1.2",
        "--out",
        str(out),
        "--format",
        "sqlite3",
        "--camera",
        "noir",
    )
    assert result.returncode == 0, result.stderr
    assert (out / "tiny" / "metadata.yaml").exists()
    assert (out / "truth" / "visible.csv").exists() and (out / "top_view.png").exists()
    assert "6 frames" in result.stdout
    info = run("bag-info", str(out / "tiny"))
    assert info.returncode == 0, info.stderr
    assert "/camera/image_raw/compressed" in info.stdout and "sensor_msgs/msg/CompressedImage" in info.stdout
    assert "images       /camera/image_raw/compressed" in info.stdout
    assert "odometry     /odom" in info.stdout  # the ground-truth odometry is not picked
    again = run(
        "--quiet", "simulate", "--scene", "tiny", "--duration-s", "1.2", "--out", str(out), "--format", "sqlite3"
    )
    assert again.returncode == 4
    assert "already exist" in again.stderr and "--overwrite" in again.stderr


@pytest.mark.parametrize(
    ("args", "code", "message"),
    [
        (["bag-info", "/nonexistent/run.mcap"], 3, "no such bag"),
        (["simulate", "--scene", "atlantis", "--out", "x"], 2, "unknown scene 'atlantis'"),
    ],
)
def test_user_errors_are_one_line(args, code, message, tmp_path):
    result = run(*args, cwd=tmp_path)
    assert result.returncode == code
    assert message in result.stderr
    assert "Traceback" not in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


def test_scene_typo_is_reported_with_file_and_key(tmp_path):
    scene = tmp_path / "mine.yaml"
    scene.write_text("seed: 3\nroute:\n  speed_row_mp: 0.5\n")
    result = run("simulate", "--scene", str(scene), "--out", str(tmp_path / "o"))
    assert result.returncode == 2
    assert "mine.yaml: route.speed_row_mp: unknown key (did you mean 'speed_row_mps'?)" in result.stderr
    assert "Traceback" not in result.stderr
    assert not (tmp_path / "o").exists()  # nothing written


def test_corrupt_bag_info(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n" + bytes(300))
    result = run("bag-info", str(bad))
    assert result.returncode == 3
    assert "cannot read this bag" in result.stderr and "Traceback" not in result.stderr
