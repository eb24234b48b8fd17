"""Remote observers through the TLS reverse proxy against the same observers direct.

Set-up as ``bench_console.py`` (the concentric scene's live cloud at 15 Hz, pre-made
frames, raw websocket observers in a separate process), twice with 10 observers:

* ``direct`` (the anchor): ``ws://`` straight to the console's port.
* ``proxy``: ``wss://`` through nginx configured by ``delineate proxy`` (the files
  ``app/console/access/proxy.py`` writes, run as they are), TLS with a certificate of a test CA,
  the observers sending the console's public origin; the console is told that origin
  (``--public-url``).

Figures per phase are ``bench_console``'s (``min_client_hz``, ``median_client_hz``,
``frame_to_wire_ms_*``, ``bytes_per_frame_per_client``, ``server_cpu_ms_per_frame``).
``proxy_vs_direct``: the proxy's slowest-client rate as a share of the direct one and
the difference of the frame-age p90 (ms). The goal: at least 0.9 of the direct rate,
and a p90 within 20 ms of it. ``nginx_cpu_ms_per_frame`` is nginx's own CPU time
(master and worker) over the proxy phase per frame published.

Run: ``python tests/benchmarks/bench_remote.py [--quick]`` (nginx must be installed).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parents[1]))

import bench_console  # noqa: E402

GOAL_RATE_SHARE = 0.9
GOAL_P90_EXTRA_MS = 20.0
CLIENTS = 10


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


class Nginx:
    """A certificate of a test CA and an nginx port, before the console exists."""

    def __init__(self, folder: Path) -> None:
        import trustme

        self.folder = folder
        authority = trustme.CA()
        issued = authority.issue_cert("localhost", "127.0.0.1")
        self.certificate, self.key = folder / "cert.pem", folder / "key.pem"
        self.cafile = folder / "ca.pem"
        issued.cert_chain_pems[0].write_to_path(str(self.certificate))
        issued.private_key_pem.write_to_path(str(self.key))
        authority.cert_pem.write_to_path(str(self.cafile))
        self.port = _free_port()
        self.public_url = f"https://localhost:{self.port}"
        self.cpu_s = 0.0

    @contextlib.contextmanager
    def route(self, console_port: int) -> Iterator[list[str]]:
        from app.console.access.proxy import ProxySettings, write_proxy_files

        settings = ProxySettings(
            public_url=self.public_url,
            console_port=console_port,
            certificate=self.certificate,
            certificate_key=self.key,
            listen_host="127.0.0.1",
        )
        conf_dir = self.folder / "nginx"
        write_proxy_files(settings, conf_dir)
        nginx = shutil.which("nginx") or "/usr/sbin/nginx"
        conf, errors = conf_dir / "nginx.conf", conf_dir / "error.log"
        process = subprocess.Popen(
            [nginx, "-p", str(conf_dir), "-c", str(conf), "-e", str(errors), "-g", "daemon off;"],
            stderr=subprocess.PIPE,
        )
        deadline = time.monotonic() + 30.0
        while True:
            try:
                socket.create_connection(("127.0.0.1", self.port), timeout=1.0).close()
                break
            except OSError:
                if process.poll() is not None or time.monotonic() > deadline:
                    process.kill()
                    _, stderr = process.communicate()
                    raise RuntimeError(f"nginx did not start: {stderr.decode()}") from None
                time.sleep(0.05)
        try:
            start = self._tree_cpu_s(process.pid)
            yield [
                self.public_url.replace("https://", "wss://") + "/",
                "--cafile",
                str(self.cafile),
                "--origin",
                self.public_url,
            ]
            self.cpu_s = self._tree_cpu_s(process.pid) - start
        except BaseException:
            log = errors.read_text() if errors.exists() else "(none)"
            print(f"nginx error log:\n{log}", file=sys.stderr)
            raise
        finally:
            process.terminate()
            process.wait(timeout=30)

    @staticmethod
    def _tree_cpu_s(pid: int) -> float:
        import psutil

        parent = psutil.Process(pid)
        total = 0.0
        for process in [parent, *parent.children(recursive=True)]:
            times = process.cpu_times()
            total += times.user + times.system
        return total


def run(quick: bool) -> dict[str, Any]:
    from hardware.sim.camera import SimCamera
    from hardware.sim.scene import load_scene

    distinct, n_frames, warmup = (10, 30, 5) if quick else (45, 150, 15)
    scene = load_scene("concentric")
    camera = SimCamera(scene, seed=1)
    travel = scene.stage.travel_mm
    box = ((0.0, 0.0, -5.0), (travel[0], travel[1], travel[2]))
    frames = bench_console.make_frames(camera, box, distinct, voxel_mm=1.5)
    with tempfile.TemporaryDirectory(prefix="bench-remote-") as folder:
        nginx = Nginx(Path(folder))
        direct = bench_console.run_phase(scene, camera, frames, CLIENTS, n_frames, warmup)
        proxied = bench_console.run_phase(
            scene,
            camera,
            frames,
            CLIENTS,
            n_frames,
            warmup,
            route=nginx.route,
            public_url=nginx.public_url,
        )
    share = proxied["min_client_hz"] / direct["min_client_hz"] if direct["min_client_hz"] else 0.0
    extra = (
        proxied["frame_to_wire_ms_p90"] - direct["frame_to_wire_ms_p90"]
        if proxied["frame_to_wire_ms_p90"] is not None
        and direct["frame_to_wire_ms_p90"] is not None
        else None
    )
    return {
        "benchmark": "bench_remote",
        "clients": CLIENTS,
        "direct": direct,
        "proxy": proxied,
        "proxy_vs_direct": {
            "min_client_hz_share": round(share, 3),
            "frame_to_wire_ms_p90_extra": None if extra is None else round(extra, 2),
        },
        "nginx_cpu_ms_per_frame": round(nginx.cpu_s * 1e3 / n_frames, 2),
        "goal": {"min_rate_share": GOAL_RATE_SHARE, "p90_extra_ms": GOAL_P90_EXTRA_MS},
        "meets_goal": bool(
            share >= GOAL_RATE_SHARE and extra is not None and extra <= GOAL_P90_EXTRA_MS
        ),
        "quick": quick,
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(),
            "python": platform.python_version(),
            "nginx": subprocess.run(
                [shutil.which("nginx") or "/usr/sbin/nginx", "-v"],
                capture_output=True,
                text=True,
            ).stderr.strip(),
        },
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer frames (2 s per phase)")
    args = parser.parse_args()
    with contextlib.redirect_stdout(sys.stderr):  # viser's banner goes to stdout
        figures = run(args.quick)
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
