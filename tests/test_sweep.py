"""``delineate sweep``: scenes x profiles x seeds x plans on Ray, resumable, loopback only.

The sweeps here are tiny (two scenes, two seeds, two plans, a 2 mm raster over a few
millimetres and an active search of 12 probes) so that they check the sweep, not the
science. Every Ray instance is started by the test's own processes: a local one by the
sweep (loopback only), and the two-node cluster inside a network and PID namespace the
test makes.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import textwrap
import threading
import time
from pathlib import Path

import psutil
import pytest

from app.experiments.sweep.spec import parse_spec
from app.experiments.sweep.table import TIMING_COLUMNS, read_rows, results_only
from hardware.errors import SceneError

pytestmark = pytest.mark.xdist_group("sweep")  # one Ray at a time: the machine has 2 cores

ROOT = Path(__file__).resolve().parents[1]
LOOPBACK = {"127.0.0.1", "::ffff:127.0.0.1", "::1"}
DELINEATE = [sys.executable, "-m", "app.cli"]

HEADER = """\
seeds = [0, 1]
training = [4, 4]
"""
CONCENTRIC = """
[[scene]]
name = "concentric"
class = "tpu"
roi = [[110, 96], [118, 96], [118, 104], [110, 104]]
"""
DISC_SCENE = """
[[scene]]
file = "disc.toml"   # no class or roi: the last sample's, in its bounding box + 4 mm
"""
PLANS = """
[[plan]]
kind = "raster"
params = { step_mm = 2.0 }

[[plan]]
kind = "active"
budgets = [8, 12]
params = { initial_probes = 6 }
"""
TINY = HEADER + CONCENTRIC + DISC_SCENE + PLANS

FAILING_PLUGIN = '''\
"""A lab's plan kind with a bug: it cannot be built for seed 1."""

import numpy as np

from analysis.planning import Plan, PlanError, register_plan


@register_plan("stripe")
def stripe(roi_xy_mm, seed, count=5, fail_seed=1, *, workspace=None):
    if seed == fail_seed:
        raise PlanError(f"stripe: cannot plan for seed {seed} (a bug in the plug-in)")
    points = np.asarray(roi_xy_mm, dtype=float)
    (x0, y0), (x1, y1) = points.min(axis=0), points.max(axis=0)
    xs = np.linspace(x0 + 0.5, x1 - 0.5, count)
    targets = np.column_stack([xs, np.full(count, (y0 + y1) / 2)])
    return Plan(kind="stripe", params={"count": count}, targets=targets)
'''


def short_temp_dir() -> Path:
    """A Ray temp dir short enough for its socket paths (at most 107 bytes)."""
    return Path(tempfile.mkdtemp(prefix="ray-", dir="/tmp"))


def sweep(spec: Path, out: Path, *args: str, env: dict | None = None, timeout: float = 300):
    return subprocess.run(
        [*DELINEATE, "sweep", str(spec), "--out", str(out), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
        env=env,
    )


class Watched:
    """A sweep run as a child process, its process tree and the addresses it listens on
    sampled while it runs (every Ray process a local sweep starts is its descendant)."""

    def __init__(self, spec: Path, out: Path, *args: str) -> None:
        self.process = subprocess.Popen(
            [*DELINEATE, "sweep", str(spec), "--out", str(out), *args],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.seen: dict[int, psutil.Process] = {}
        self.listening: set[str] = set()
        self.peers: set[str] = set()

    def sample(self) -> None:
        try:
            tree = [psutil.Process(self.process.pid)]
            tree += tree[0].children(recursive=True)
        except psutil.NoSuchProcess:
            return
        for child in tree:
            self.seen.setdefault(child.pid, child)
            try:
                for connection in child.net_connections(kind="inet"):
                    if connection.status == psutil.CONN_LISTEN:
                        self.listening.add(connection.laddr.ip)
                    if connection.raddr:
                        self.peers.add(connection.raddr.ip)
            except (psutil.NoSuchProcess, psutil.AccessDenied):
                continue

    def running(self) -> bool:
        self.sample()
        return self.process.poll() is None

    def finish(self, timeout: float = 300) -> tuple[int, str, str]:
        deadline = time.monotonic() + timeout
        while self.running():
            assert time.monotonic() < deadline, "the sweep did not finish"
            time.sleep(0.2)
        stdout, stderr = self.process.communicate()
        return self.process.returncode, stdout, stderr

    def left_behind(self) -> list[psutil.Process]:
        """Processes of the sweep still alive a few seconds after it ended."""
        others = [p for pid, p in self.seen.items() if pid != self.process.pid]
        _, alive = psutil.wait_procs(others, timeout=10)
        return alive


DISC = """\
name = "disc"
description = "A small TPU disc on a PLA 15 % plate (a scene file no bundle has)."

[[samples]]
name = "plate"
material = "pla15"
shape = "box"
center_xy_mm = [60.0, 60.0]
size_xy_mm = [30.0, 30.0]
height_mm = 6.0

[[samples]]
name = "disc"
material = "tpu"
shape = "cylinder"
center_xy_mm = [60.0, 60.0]
radius_mm = 4.5
height_mm = 3.0
on = "plate"

[[microphones]]
name = "left"
position_mm = [30.0, 60.0, 0.0]

[[microphones]]
name = "right"
position_mm = [90.0, 50.0, 0.0]

[camera]
position_mm = [60.0, 0.0, 340.0]
look_at_mm = [60.0, 60.0, 0.0]
up_hint = [0.0, 1.0, 0.0]
"""


@pytest.fixture(scope="module")
def tiny_spec(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("spec")
    (folder / "disc.toml").write_text(DISC)
    spec = folder / "tiny.toml"
    spec.write_text(TINY)
    return spec


@pytest.fixture(scope="module")
def one_worker(tiny_spec, tmp_path_factory):
    """The tiny sweep on one local worker: (its folder, its rows, its stdout, stderr)."""
    out = tmp_path_factory.mktemp("one") / "sweep"
    temp = short_temp_dir()
    try:
        watched = Watched(tiny_spec, out, "--workers", "1", "--ray-temp-dir", str(temp))
        code, stdout, stderr = watched.finish()
        assert code == 0, stderr[-3000:]
    finally:
        shutil.rmtree(temp, ignore_errors=True)
    assert len(watched.seen) > 3, "Ray's processes were not seen"
    assert watched.listening and watched.listening <= LOOPBACK, (
        f"the local Ray listened on {watched.listening}"
    )
    assert watched.peers <= LOOPBACK, f"the sweep's processes talked to {watched.peers}"
    assert not watched.left_behind(), "the local Ray outlived the sweep"
    return out, read_rows(out / "rows.parquet"), stdout, stderr


def test_a_sweep_writes_one_row_per_task_and_budget_and_says_what_it_found(one_worker):
    out, rows, stdout, stderr = one_worker
    tasks = {(r["scene"], r["seed"], r["plan"]) for r in rows}
    assert len(tasks) == 2 * 2 * 2
    assert all(r["error"] is None for r in rows)
    for scene in ("concentric", "disc"):
        for seed in (0, 1):
            raster = [
                r for r in rows if (r["scene"], r["seed"], r["plan"]) == (scene, seed, "raster")
            ]
            active = [
                r for r in rows if (r["scene"], r["seed"], r["plan"]) == (scene, seed, "active")
            ]
            # 2 mm over 8 mm, and over the disc's 9 mm grown by 4 mm each way
            assert len(raster) == 1 and raster[0]["probes"] == {"concentric": 25, "disc": 81}[scene]
            assert [r["budget"] for r in active] == [8, 12]
            assert [r["probes"] for r in active] == [8, 12]
            for row in raster + active:
                assert 0 < row["mean_mm"] <= row["hausdorff_mm"] < 12, row
                assert row["motion_s"] > 0 and row["true_boundary_mm"] > 0
    assert "Ray: a local instance on 127.0.0.1, 1 CPUs" in stderr
    assert "8 tasks: 0 done before, 8 run now, 0 failed" in stderr
    assert "8/8 tasks" in stderr  # the progress line (not a terminal: one per task)
    assert "about 0:" in stderr  # the estimated time left
    summary = json.loads((out / "summary.json").read_text())
    assert summary["ray_nodes"] == ["127.0.0.1"] and summary["ray_start_s"] > 0
    concentric = next(g for g in summary["groups"] if g["scene"] == "concentric")
    raster_rows = [r for r in rows if r["scene"] == "concentric" and r["plan"] == "raster"]
    assert concentric["raster"]["mean_mm"] == pytest.approx(  # the median of two seeds
        sorted(r["mean_mm"] for r in raster_rows)[0] / 2
        + sorted(r["mean_mm"] for r in raster_rows)[1] / 2,
        abs=1e-4,
    )
    active = next(p for p in concentric["plans"] if p["plan"] == "active")
    assert set(active["reach_by_seed"]) == {"0", "1"}
    for line in ("concentric     evidence   raster", "disc           evidence   active"):
        assert line in stdout
    for scene in ("concentric", "disc"):
        assert (out / "plots" / f"{scene}-evidence.png").stat().st_size > 10_000


def test_a_stopped_sweep_resumes_to_the_same_table(one_worker, tiny_spec, tmp_path):
    """Ctrl-C on a sweep of two workers keeps every finished task's rows; run again, it
    runs only the rest, and the table is the one a single worker gives (so two workers
    give the same rows as one)."""
    reference = one_worker[1]
    out = tmp_path / "stopped"
    temp = short_temp_dir()
    try:
        watched = Watched(tiny_spec, out, "--workers", "2", "--ray-temp-dir", str(temp))
        table = out / "rows.parquet"
        deadline = time.monotonic() + 240
        # the process tree is sampled on a thread of its own (a dozen processes' sockets
        # are slow to read on a loaded machine), so Ctrl-C follows the first rows at once
        sampling = threading.Event()

        def sample() -> None:
            while not sampling.wait(0.5):
                watched.sample()

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        try:
            while not (table.exists() and read_rows(table)):
                assert watched.process.poll() is None, watched.process.communicate()[1][-3000:]
                assert time.monotonic() < deadline, "no task finished"
                time.sleep(0.1)
            watched.process.send_signal(signal.SIGINT)  # Ctrl-C
        finally:
            sampling.set()
            sampler.join()
        code, _, stderr = watched.finish(timeout=120)
        assert code == 130, stderr[-3000:]
        assert "stopped; every finished task's rows are in" in stderr
        assert not watched.left_behind(), "the local Ray outlived the stopped sweep"
        kept = {r["task_id"] for r in read_rows(table)}
        assert 1 <= len(kept) < 8

        # a RAY_ADDRESS left in the environment (for --address) does not divert it
        elsewhere = {**os.environ, "RAY_ADDRESS": "127.0.0.1:9"}
        done = sweep(tiny_spec, out, "--workers", "2", "--ray-temp-dir", str(temp), env=elsewhere)
    finally:
        shutil.rmtree(temp, ignore_errors=True)
    assert done.returncode == 0, done.stderr[-3000:]
    assert f"8 tasks: {len(kept)} done before, {8 - len(kept)} run now" in done.stderr
    rows = read_rows(table)
    assert results_only(rows) == results_only(reference)
    assert {r["task_wall_s"] for r in rows} != {None}  # the timing columns are there
    assert set(TIMING_COLUMNS) <= set(rows[0])


def test_a_failing_task_leaves_its_error_in_its_row_and_the_others_go_on(tmp_path):
    plugins = tmp_path / "plugins"
    plugins.mkdir()
    (plugins / "buggy_plans.py").write_text(FAILING_PLUGIN)
    spec = tmp_path / "buggy.toml"
    spec.write_text(
        textwrap.dedent(
            """\
            seeds = [0, 1]
            training = [4, 4]

            [[scene]]
            name = "concentric"
            class = "tpu"
            roi = [[110, 96], [118, 96], [118, 104], [110, 104]]

            [[plan]]
            kind = "stripe"
            params = { count = 5 }
            """
        )
    )
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(plugins), str(ROOT)]),
        "DELINEATE_PLUGINS": "buggy_plans",
    }
    temp = short_temp_dir()
    try:
        done = sweep(spec, tmp_path / "out", "--workers", "1", "--ray-temp-dir", str(temp), env=env)
    finally:
        shutil.rmtree(temp, ignore_errors=True)
    assert done.returncode == 1, done.stderr[-3000:]
    assert "1 task(s) failed; the error is in each one's row" in done.stderr
    rows = read_rows(tmp_path / "out" / "rows.parquet")
    by_seed = {r["seed"]: r for r in rows}
    assert len(rows) == 2
    assert by_seed[1]["error"] == "PlanError: stripe: cannot plan for seed 1 (a bug in the plug-in)"
    assert by_seed[1]["mean_mm"] is None and by_seed[1]["probes"] is None
    assert by_seed[0]["error"] is None and by_seed[0]["probes"] == 5 and by_seed[0]["mean_mm"] > 0
    assert "failed: seed 1" in done.stdout


def _namespace_prefix() -> list[str]:
    base = ["unshare", "--net", "--pid", "--fork", "--mount-proc"]
    return base if os.geteuid() == 0 else [*base[:1], "--map-root-user", *base[1:]]


def test_a_two_node_cluster_gives_the_same_rows(one_worker, tmp_path):
    """``ray start --head`` and a second ``ray start --address`` node, one CPU each, in a
    network namespace of the test's own (only its loopback), then ``sweep --address``."""
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        if os.environ.get("DELINEATE_TEST_SETUP"):
            pytest.fail("unshare and ip (util-linux, iproute2) are needed: run tools/dev test")
        pytest.skip("unshare or ip is missing")
    # the tiny sweep's concentric half: its four tasks, the same ids as the reference's
    reference = [r for r in one_worker[1] if r["scene"] == "concentric"]
    spec = tmp_path / "concentric.toml"
    spec.write_text(HEADER + CONCENTRIC + PLANS)
    ray = Path(sys.executable).with_name("ray")
    temp = short_temp_dir()
    out = tmp_path / "cluster"
    script = tmp_path / "cluster.sh"
    script.write_text(
        textwrap.dedent(
            f"""\
            set -e
            ip link set lo up
            {ray} start --head --port=6390 --num-cpus=1 --temp-dir={temp} \\
                --include-dashboard=false --disable-usage-stats > {tmp_path}/head.log 2>&1
            {ray} start --address=127.0.0.1:6390 --num-cpus=1 --disable-usage-stats \\
                > {tmp_path}/node.log 2>&1
            set +e
            {" ".join(DELINEATE)} sweep {spec} --out {out} --address 127.0.0.1:6390
            code=$?
            ip -o addr show > {tmp_path}/addresses.txt
            {ray} stop --force > /dev/null 2>&1
            exit $code
            """
        )
    )
    try:
        done = subprocess.run(
            [*_namespace_prefix(), "bash", str(script)],
            capture_output=True,
            text=True,
            timeout=420,
            cwd=ROOT,
        )
    finally:
        shutil.rmtree(temp, ignore_errors=True)
    logs = "".join(p.read_text()[-1500:] for p in tmp_path.glob("*.log"))
    assert done.returncode == 0, done.stderr[-3000:] + logs
    assert "Ray: the cluster at 127.0.0.1, 127.0.0.1, 2 CPUs" in done.stderr
    addresses = (tmp_path / "addresses.txt").read_text()
    assert "lo" in addresses and "eth" not in addresses  # the namespace has loopback alone
    rows = read_rows(out / "rows.parquet")
    assert results_only(rows) == results_only(reference)
    assert len({r["node"] for r in rows}) == 2, "both nodes ran tasks"


def test_without_ray_the_sweep_says_how_to_install_it(tiny_spec, tmp_path):
    code = (
        "import sys; sys.modules['ray'] = None\n"
        "from app.cli import main\n"
        f"main(['sweep', {str(tiny_spec)!r}, '--out', {str(tmp_path / 'out')!r}])\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT
    )
    assert done.returncode == 2
    assert "optional extra" in done.stderr and "uv sync --all-extras" in done.stderr
    assert not (tmp_path / "out").exists()


def test_a_sweep_will_not_write_into_a_folder_it_did_not_make(tiny_spec, tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    done = sweep(tiny_spec, tmp_path)
    assert done.returncode == 2
    assert "is not a sweep's folder: it is left alone" in done.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]


def test_a_sweep_folder_holding_a_file_sweep_did_not_write_is_refused(
    one_worker, tiny_spec, tmp_path
):
    """The folder's manifest lists what sweep wrote; a summary.txt or a figure of the
    user's own is named and left as it is, nothing is written."""
    import json

    out = tmp_path / "sweep"
    shutil.copytree(one_worker[0], out)
    manifest = json.loads((out / ".delineate-manifest.json").read_text())
    assert manifest["written_by"] == "sweep"
    assert {"sweep.toml", "rows.parquet", "summary.json", "summary.txt", "plots"} <= set(
        manifest["files"]
    )
    (out / "plots" / "mine.png").write_text("kept")  # inside its own plots/: its to replace
    (out / "notes.md").write_text("mine")
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    done = sweep(tiny_spec, out)
    assert done.returncode == 2
    assert "holds what sweep did not write (notes.md)" in done.stderr
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before


# -- the spec: every mistake is named before anything runs ---------------------------------


def spec_of(extra: str, plans: str = '[[plan]]\nkind = "raster"\n') -> dict:
    import tomllib

    return tomllib.loads(extra + "\n" + plans)


ROI = "[[110, 96], [118, 96], [118, 104], [110, 104]]"
SCENE = f'[[scene]]\nname = "concentric"\nclass = "tpu"\nroi = {ROI}\n'


@pytest.mark.parametrize(
    ("text", "plans", "message"),
    [
        (
            SCENE,
            '[[plan]]\nkind = "zigzag"\n',
            "plan[0].kind: no plan kind 'zigzag'; known: active",
        ),
        (SCENE.replace('"tpu"', '"steel"'), None, "scene[0].class: 'steel' is not a material"),
        (
            SCENE.replace(ROI, "[[300, 300], [310, 300], [310, 310]]"),
            None,
            "lies (mostly) outside the stage",
        ),
        ('[[scene]]\nname = "nowhere"\nclass = "tpu"\n', None, "no bundled scene 'nowhere'"),
        ("seeds = [0, 0]\n" + SCENE, None, "seeds: a seed appears twice"),
        (
            'profiles = ["noisy"]\n' + SCENE,
            None,
            "no bundled profile 'noisy'; bundled: evidence, ideal",
        ),
        (SCENE, '[[plan]]\nkind = "spokes"\n', "plan[0].counts: required field is missing"),
        (
            SCENE,
            '[[plan]]\nkind = "active"\nbudgets = [20]\nparams = { roi_xy_mm = [] }\n',
            "params.roi_xy_mm: is set by the sweep",
        ),
        (
            SCENE,
            '[[plan]]\nkind = "active"\nbudgets = [20]\nparams = { kappa_typo = 1 }\n',
            "plan 'active' on scene 'concentric'",
        ),
        (SCENE, '[[plan]]\nkind = "raster"\nbudget = 3\n', "plan[0].budget: unknown field"),
        (
            SCENE,
            '[[plan]]\nkind = "raster"\nparams = { step_mm = 0.01 }\n',
            "params.step_mm = 0.01 mm is finer than the 0.1 mm",
        ),
        (
            SCENE.replace(ROI, "[[20, 20], [180, 20], [180, 180], [20, 180]]"),
            '[[plan]]\nkind = "raster"\nparams = { step_mm = 0.5 }\n',
            "makes a raster of 103,041 probes, over the 10,000",
        ),
        (
            SCENE,
            '[[plan]]\nkind = "raster"\n[[plan]]\nkind = "raster"\n',
            "two plans share a label",
        ),
    ],
)
def test_a_bad_spec_is_refused_with_the_field_named(text, plans, message):
    with pytest.raises(SceneError) as caught:
        parse_spec(spec_of(text, plans) if plans is not None else spec_of(text))
    assert message in str(caught.value)


def test_auto_budgets_follow_the_raster_and_the_spokes():
    spec = parse_spec(
        spec_of(
            SCENE,
            '[[plan]]\nkind = "raster"\n[[plan]]\nkind = "spokes"\ncounts = [4]\n'
            '[[plan]]\nkind = "active"\nbudgets = "auto"\nparams = { initial_probes = 6 }\n',
        )
    )
    tasks = spec.tasks()
    assert [t.plan.label for t in tasks] == ["raster", "spokes", "active"]
    # an 8 x 8 mm ROI: 81 raster points, a tenth is 8 (at least initial + 1 = 7); the
    # largest budget is the larger of twice that (16) and the spokes' probes (4 x 4 + 1)
    assert tasks[2].plan.budgets == (8, 17)
    assert len({t.task_id for t in tasks}) == 3
