"""The ``delineate`` command line as a user runs it."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def run(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    exe = Path(sys.executable).with_name("delineate")
    return subprocess.run(
        [str(exe), *args], capture_output=True, text=True, check=check, timeout=300, cwd=ROOT
    )


def test_help_lists_the_subcommands_with_one_line_help():
    out = run("--help").stdout
    listing = out[out.index("subcommands") :]
    commands = re.findall(r"• (\w+) ", listing)
    assert set(commands) >= {"scenes", "probe", "scan", "serve", "review", "calibrate", "train"}
    assert commands == sorted(commands, key=listing.index)
    # each entry is one sentence (wrapped to the terminal): no blank line inside the list
    entries = listing.split("•")[1:]
    for entry in entries:
        text = " ".join(" ".join(entry.splitlines()).replace("│", " ").split()).rstrip("╰─╯ ")
        assert text.count(". ") == 0 and text.endswith("."), text
    assert "Palpate one point" in out


def test_the_cli_loads_no_bench_library_until_a_command_needs_a_bench():
    # --help, bad arguments and the file commands answer without scipy and open3d
    # (3 s of imports on a 2-core machine)
    code = (
        "import sys, app.cli; "
        "print(sorted(m for m in ('scipy.signal', 'open3d', 'viser', 'sklearn') "
        "if m in sys.modules))"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT
    )
    assert done.stdout.strip() == "[]"


def test_scenes_lists_the_bundled_scenes():
    rows = json.loads(run("scenes", "--json").stdout)
    assert [r["name"] for r in rows] == ["calibration", "concentric", "materials", "porcine"]
    materials = next(r for r in rows if r["name"] == "materials")
    assert set(materials["samples"]) == {"pla15", "pla5", "tpu", "porcine"}


def test_probe_json_gives_the_figures_and_a_plot(tmp_path):
    plot = tmp_path / "probe.png"
    out = run("probe", "--scene", "materials", "--sample", "tpu", "--json", "--plot", str(plot))
    result = json.loads(out.stdout)
    for key in ("stiffness_n_per_mm", "indentation_mm", "peak_force_n", "stop_reason"):
        assert key in result
    assert result["stop_reason"] == "threshold"
    assert abs(result["stiffness_n_per_mm"] / 7.8982 - 1) < 0.1
    assert 0.95 < result["peak_force_n"] < 1.3
    assert len(result["mfcc_left"]) == len(result["mfcc_right"]) == 12
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_probe_at_coordinates():
    result = json.loads(
        run("probe", "--scene", "materials", "--x", "145", "--y", "145", "--json").stdout
    )
    assert result["sample"] is None
    assert result["x_mm"] == 145.0 and abs(result["stiffness_n_per_mm"] / 0.3286 - 1) < 0.25


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("probe", "--sample", "granite"), "has no sample 'granite'"),
        (("probe", "--x", "10"), "give both --x and --y"),
        (("probe", "--x", "250", "--y", "10"), "outside the X travel"),
        (("probe", "--scene", "atlantis"), "no bundled scene 'atlantis'"),
        (("probe", "--force-threshold-n", "9"), "force_threshold_n must be below the force limit"),
    ],
)
def test_bad_input_gets_a_clear_error(args, message):
    result = run(*args, check=False)
    assert result.returncode == 2
    assert message in result.stderr
    assert "Traceback" not in result.stderr


def test_bench_file_sets_scene_and_probe_settings(tmp_path):
    bench = tmp_path / "bench.toml"
    bench.write_text(
        '[bench]\nkind = "sim"\nscene = "concentric"\n\n[probe]\nforce_threshold_n = 0.5\n'
    )
    result = json.loads(run("probe", "--bench-file", str(bench), "--json").stdout)
    assert result["scene"] == "concentric"
    assert result["peak_force_n"] < 0.8


def test_serial_bench_is_refused_with_a_clear_message(tmp_path):
    bench = tmp_path / "bench.toml"
    bench.write_text('[bench]\nkind = "serial"\nport = "/dev/ttyACM7"\n')
    result = run("probe", "--bench-file", str(bench), check=False)
    assert result.returncode == 2
    assert "/dev/ttyACM7" in result.stderr


def test_devices_lists_cameras_audio_inputs_and_serial_ports_as_json():
    listing = json.loads(run("devices", "--json").stdout)
    assert set(listing) == {"cameras", "audio_inputs", "serial", "problems"}
    assert listing["cameras"] == []  # no RealSense on a test machine
    for port in listing["serial"]:
        assert set(port) == {"device", "description", "hwid"}
    for device in listing["audio_inputs"]:
        assert device["max_input_channels"] > 0
    text = run("devices").stdout
    assert "no RealSense found" in text


def test_the_cli_uses_the_kernels_compiled_into_its_environment(tmp_path, monkeypatch):
    """Run outside ``tools/dev`` (``.venv/bin/delineate``), the CLI still finds the numba
    kernels set-up compiled (a probe: 9 s instead of 42 s here), and a cache the user
    chose stands."""
    import os
    import sys

    from app.cli import use_the_environments_kernel_cache

    monkeypatch.setattr(sys, "prefix", str(tmp_path))
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    use_the_environments_kernel_cache()
    assert "NUMBA_CACHE_DIR" not in os.environ  # no cache was compiled here: numba's own
    (tmp_path / "numba-cache").mkdir()
    use_the_environments_kernel_cache()
    assert os.environ["NUMBA_CACHE_DIR"] == str(tmp_path / "numba-cache")
    monkeypatch.setenv("NUMBA_CACHE_DIR", "/somewhere/mine")
    use_the_environments_kernel_cache()
    assert os.environ["NUMBA_CACHE_DIR"] == "/somewhere/mine"


def test_counts_read_right_in_the_singular_and_the_plural():
    from app.bench.wording import counted

    assert [counted(n, "probe") for n in (0, 1, 2, 1200)] == [
        "0 probes",
        "1 probe",
        "2 probes",
        "1,200 probes",
    ]
    assert counted(1, "vertex") == "1 vertex" and counted(3, "vertex") == "3 vertices"
