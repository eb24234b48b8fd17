"""The ``delineate`` command line."""

from __future__ import annotations

import json
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Annotated, Literal

import tyro

from app.benches import build_bench
from app.config import Config, ConfigError, SerialBenchConfig, SimBenchConfig, load_config
from hardware.errors import BenchError, SceneError
from hardware.sim.scene import bundled_scene_names, load_scene


def _config(bench_file: Path | None) -> Config:
    return load_config(bench_file) if bench_file is not None else Config()


def scenes(json_output: Annotated[bool, tyro.conf.arg(name="json")] = False) -> None:
    """List the bundled simulated scenes and their samples."""
    rows = []
    for name in bundled_scene_names():
        scene = load_scene(name)
        rows.append(
            {
                "name": name,
                "description": scene.description,
                "samples": {s.name: s.material for s in scene.samples},
            }
        )
    if json_output:
        print(json.dumps(rows, indent=2))
        return
    for row in rows:
        samples = ", ".join(f"{k} ({v})" for k, v in row["samples"].items())
        print(f"{row['name']:<12} {row['description']}\n{'':<12} samples: {samples}")


def probe(
    bench: Literal["sim", "serial"] | None = None,
    port: str | None = None,
    scene: str = "materials",
    sample: str | None = None,
    x: float | None = None,
    y: float | None = None,
    seed: int = 0,
    force_threshold_n: float | None = None,
    feed_mm_s: float | None = None,
    bench_file: Path | None = None,
    json_output: Annotated[bool, tyro.conf.arg(name="json")] = False,
    plot: Path | None = None,
) -> None:
    """Palpate one point (a sample's centre, or --x/--y in mm) and print its features.

    Args:
        bench: Which bench: the simulated twin (default) or the real one over serial.
        port: Serial port of the real bench (default from the bench file, else /dev/ttyACM0).
        scene: Bundled scene name or path to a scene file (simulated bench).
        sample: Sample whose centre to probe (default: the scene's first sample).
        x: Stage X of the probe point, mm.
        y: Stage Y of the probe point, mm.
        seed: Simulator seed.
        force_threshold_n: Stop the descent at this force, N.
        feed_mm_s: Descent feed while recording, mm/s.
        bench_file: TOML bench file (bench, probe settings, console).
        json_output: Print one JSON object instead of a summary.
        plot: Save force-displacement and both spectrograms to this PNG.
    """
    from app.probing import probe_once, resolve_target, result_summary

    config = _config(bench_file)
    bench_config = config.bench
    if bench == "serial" and not isinstance(bench_config, SerialBenchConfig):
        bench_config = SerialBenchConfig()
    elif bench == "sim" and not isinstance(bench_config, SimBenchConfig):
        bench_config = SimBenchConfig()
    if isinstance(bench_config, SerialBenchConfig) and port is not None:
        bench_config = replace(bench_config, port=port)
    elif port is not None:
        raise ValueError("--port is for the serial bench: add --bench serial")
    if isinstance(bench_config, SimBenchConfig):
        bench_config = replace(
            bench_config,
            scene=scene if bench_file is None or scene != "materials" else bench_config.scene,
            seed=seed if seed else bench_config.seed,
        )
    settings = config.probe
    if force_threshold_n is not None:
        settings = replace(settings, force_threshold_n=force_threshold_n)
    if feed_mm_s is not None:
        settings = replace(settings, feed_mm_s=feed_mm_s)
    device = build_bench(bench_config)
    try:
        tx, ty, sample_name = resolve_target(device, sample, x, y)
        result = probe_once(device, tx, ty, settings, sample=sample_name)
    finally:
        device.close()
    summary = result_summary(result, device.scene or device.kind)
    if plot is not None:
        from app.plots import plot_probe

        summary["plot"] = str(plot_probe(result, plot))
    if json_output:
        print(json.dumps(summary))
        return
    print(
        f"probe at ({summary['x_mm']:.2f}, {summary['y_mm']:.2f}) mm on {summary['scene']}"
        + (f" / {sample_name}" if sample_name else "")
    )
    print(f"  stop reason   {summary['stop_reason']}")
    if summary.get("stiffness_n_per_mm") is not None:
        print(f"  stiffness     {summary['stiffness_n_per_mm']:.4f} N/mm")
        print(f"  indentation   {summary['indentation_mm']:.4f} mm")
        print(f"  smoothness    {summary['smoothness']:.5f}")
    print(f"  peak force    {summary['peak_force_n']:.4f} N")
    if plot is not None:
        print(f"  plot          {summary['plot']}")


def serve(
    scene: str = "materials",
    host: str = "127.0.0.1",
    port: int = 8080,
    bench_file: Path | None = None,
) -> None:
    """Start the browser console on the simulated bench and print its URL.

    Args:
        scene: Bundled scene name or path to a scene file.
        host: Interface to listen on. Anything but loopback is reachable by others.
        port: TCP port (0 picks a free one).
        bench_file: TOML bench file.
    """
    from app.console.server import start_console

    config = _config(bench_file)
    if bench_file is not None and isinstance(config.bench, SimBenchConfig) and scene == "materials":
        scene = config.bench.scene
    console = start_console(load_scene(scene), host=host, port=port)
    print(f"delineate console: {console.url}  (scene {scene}; Ctrl-C to stop)", flush=True)
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        console.stop()


def devices(json_output: Annotated[bool, tyro.conf.arg(name="json")] = False) -> None:
    """List the devices a real bench could use (serial ports for now)."""
    from hardware.arduino.driver import list_serial_ports

    ports = list_serial_ports()
    if json_output:
        print(json.dumps({"serial": ports}, indent=2))
        return
    if not ports:
        print(
            "serial ports: none found (is the Mega plugged in? on Linux it shows as /dev/ttyACM*)"
        )
    for p in ports:
        print(f"serial  {p['device']:<16} {p['description']}  {p['hwid']}")


COMMANDS = {"scenes": scenes, "probe": probe, "serve": serve, "devices": devices}


def main(argv: list[str] | None = None) -> None:
    """Entry point of the ``delineate`` console script."""
    try:
        tyro.extras.subcommand_cli_from_dict(
            COMMANDS,
            prog="delineate",
            description="delineate: multimodal palpation bench for tissue boundary delineation.",
            args=argv,
        )
    except (BenchError, SceneError, ConfigError, ValueError, KeyError) as error:
        message = error.args[0] if isinstance(error, KeyError) and error.args else error
        print(f"delineate: error: {message}", file=sys.stderr)
        raise SystemExit(2) from None


if __name__ == "__main__":
    main()
