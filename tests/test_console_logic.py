"""The console's logic without a browser: picking, drawing, plans from drawings, the
scan state fed by events, probability maps and the per-browser drawing helpers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from analysis.maps import MapError, interpolated_map, level_lines, radial_grid_map, spokes_from_plan
from analysis.planning import MotionModel, PlanError, Workspace, spokes
from app.console.control import (
    ControlError,
    PlanParameters,
    describe_plan,
    plan_from_drawing,
    probe_settings,
)
from app.console.drawing import Drawing, DrawingError
from app.console.picking import PickError, pick, pick_cloud, screen_ray
from app.console.views import colour_bar_html, map_mesh, spectrogram_image
from app.recording.bus import (
    JobStateChanged,
    ProbeClassified,
    ProbeCompleted,
    ProbeStarted,
    Progress,
)
from app.recording.probability_colours import probability_rgb
from app.recording.scan_state import ScanState
from hardware.interfaces import AudioClip, ProbeSettings, ProbeTrace, StopReason

# -- picking ------------------------------------------------------------------------------


def test_a_click_picks_the_nearest_surface_point_along_the_ray():
    rng = np.random.default_rng(0)
    table = np.column_stack(
        [rng.uniform(0, 200, 20000), rng.uniform(0, 200, 20000), np.zeros(20000)]
    )
    block = np.column_stack(
        [rng.uniform(90, 110, 4000), rng.uniform(90, 110, 4000), np.full(4000, 20.0)]
    )
    cloud = np.vstack([table, block])
    origin_m = (0.100, 0.050, 0.300)
    target = np.array([100.0, 100.0, 20.0])
    direction = target - np.array(origin_m) * 1000
    hit = pick(origin_m, tuple(direction), cloud)
    assert hit.source == "cloud"
    assert np.linalg.norm(np.array(hit.xyz_mm) - target) < 1.5  # the block's top, not the table
    # beside the block the same ray direction reaches the table
    off = np.array([150.0, 150.0, 0.0]) - np.array(origin_m) * 1000
    assert abs(pick(origin_m, tuple(off), cloud).xyz_mm[2]) < 1e-9


def test_a_click_into_a_small_depth_hole_picks_its_rim_not_the_table():
    # a 1.5 mm grid (the live cloud's decimation) on a 20 mm top, with a 4 mm hole
    x, y = np.meshgrid(np.arange(80, 120, 1.5), np.arange(80, 120, 1.5))
    top = np.column_stack([x.ravel(), y.ravel(), np.full(x.size, 20.0)])
    centre = np.array([100.25, 100.25])
    top = top[np.hypot(*(top[:, :2] - centre).T) > 2.0]
    hit = pick((0.10025, 0.10025, 0.300), (0.0, 0.0, -1.0), top)
    assert hit.source == "cloud" and hit.xyz_mm[2] == pytest.approx(20.0)
    assert np.hypot(hit.xyz_mm[0] - 100.25, hit.xyz_mm[1] - 100.25) < 3.0
    # a large hole is still a hole: the table plane
    far = top[np.hypot(*(top[:, :2] - centre).T) > 10.0]
    assert pick((0.10025, 0.10025, 0.300), (0.0, 0.0, -1.0), far).source == "plane"


def test_without_cloud_points_a_click_meets_the_plane_and_a_bad_ray_is_refused():
    hit = pick((0.1, 0.1, 0.3), (0.0, 0.0, -1.0), None, plane_z_mm=5.0)
    assert hit.source == "plane" and hit.xyz_mm == pytest.approx((100.0, 100.0, 5.0))
    with pytest.raises(PickError, match="away"):
        pick((0.1, 0.1, 0.3), (0.0, 0.0, 1.0), None)
    with pytest.raises(PickError, match="finite"):
        pick((0.1, 0.1, 0.3), (float("nan"), 0.0, -1.0), None)
    with pytest.raises(PickError, match="3-vector"):
        pick((0.1, 0.1), (0.0, 0.0, -1.0), None)  # type: ignore[arg-type]
    assert pick_cloud(np.zeros(3), np.array([0.0, 0.0, 1.0]), np.zeros((0, 3))) is None


def test_screen_ray_through_the_centre_looks_along_the_camera_axis():
    # a camera looking straight down (+Z of the camera = -Z of the world)
    wxyz = (0.0, 1.0, 0.0, 0.0)  # 180 degrees about X
    origin, d = screen_ray((0.1, 0.1, 0.3), wxyz, math.radians(60), 1.5, (0.5, 0.5))
    assert origin == pytest.approx([0.1, 0.1, 0.3])
    assert d == pytest.approx([0.0, 0.0, -1.0], abs=1e-9)
    _, right = screen_ray((0.1, 0.1, 0.3), wxyz, math.radians(60), 1.5, (1.0, 0.5))
    assert right[0] > 0 and math.degrees(math.atan2(right[0], -right[2])) == pytest.approx(
        math.degrees(math.atan(math.tan(math.radians(30)) * 1.5)), abs=1e-6
    )


# -- drawing ------------------------------------------------------------------------------


def _square(drawing: Drawing, size: float = 10.0) -> None:
    for x, y in ((0, 0), (size, 0), (size, size), (0, size)):
        drawing.add((100 + x, 100 + y, 5.0))


def test_polygon_close_undo_clear_and_refusals_change_nothing():
    d = Drawing()
    with pytest.raises(DrawingError, match="at least 3"):
        d.close()
    _square(d)
    with pytest.raises(DrawingError, match="cross itself"):
        d.add((110.0, 105.0, 5.0))  # a bow-tie
    assert len(d.vertices) == 4
    with pytest.raises(DrawingError, match="mm from the last"):
        d.add((100.05, 110.0, 5.0))
    d.close()
    assert d.ready and d.roi_xy_mm().shape == (4, 2)
    with pytest.raises(DrawingError, match="closed"):
        d.add((90.0, 90.0, 5.0))
    assert d.outline_mm().shape == (5, 3)  # closed: the first vertex repeated
    d.undo()  # reopens
    assert not d.closed and len(d.vertices) == 4
    d.undo()
    assert len(d.vertices) == 3
    d.clear()
    assert d.vertices == [] and not d.ready
    with pytest.raises(DrawingError, match="nothing to undo"):
        d.undo()
    with pytest.raises(DrawingError, match="finite"):
        d.add((float("inf"), 0.0, 0.0))
    with pytest.raises(DrawingError, match="unknown drawing mode"):
        d.set_mode("lasso")


def test_a_tiny_polygon_or_thin_box_is_refused():
    d = Drawing()
    for point in ((100, 100, 0), (100.5, 100, 0), (100.5, 100.5, 0)):
        d.add(point)
    with pytest.raises(DrawingError, match="encloses"):
        d.close()
    d.set_box((100, 100, 0), (130, 100.4, 0))
    with pytest.raises(DrawingError, match="thinner"):
        d.roi_xy_mm()
    d.set_box((100, 100, 0), (130, 120, 3))
    assert d.roi_xy_mm().tolist() == [[100, 100], [130, 100], [130, 120], [100, 120]]
    with pytest.raises(DrawingError, match="not a polyline"):
        d.line_xy_mm()


# -- plans from drawings ------------------------------------------------------------------


def test_each_plan_kind_comes_from_the_drawing_and_is_validated():
    workspace = Workspace()
    d = Drawing()
    _square(d)
    d.close()
    params = PlanParameters(n_spokes=6, spoke_step_mm=2.0, margin_mm=2.0, raster_step_mm=2.0)
    radial = plan_from_drawing("spokes", d, params, workspace)
    assert radial.kind == "spokes" and len(radial.params["spoke_angles_deg"]) == 6
    grid = plan_from_drawing("raster", d, params, workspace)
    assert grid.probe_count == 36  # 6 x 6 over the 10 mm square at 2 mm
    assert grid.targets.min(axis=0).tolist() == [100.0, 100.0]
    single = plan_from_drawing("single", d, params, workspace)
    assert single.targets.tolist() == [[100.0, 110.0]]  # the last vertex
    with pytest.raises(ControlError, match="not a polyline"):
        plan_from_drawing("polyline", d, params, workspace)
    line = Drawing(mode="polyline")
    line.add((100, 100, 0))
    line.add((110, 100, 0))
    along = plan_from_drawing("polyline", line, PlanParameters(spacing_mm=2.0), workspace)
    assert along.probe_count == 6
    with pytest.raises(ControlError, match="close the polygon"):
        plan_from_drawing("spokes", Drawing(), params, workspace)
    with pytest.raises(ControlError, match="n_spokes must be between"):
        plan_from_drawing("spokes", d, PlanParameters(n_spokes=500), workspace)
    with pytest.raises(ControlError, match="must be a number"):
        plan_from_drawing("spokes", d, PlanParameters(margin_mm=float("nan")), workspace)
    with pytest.raises(ControlError, match="unknown plan kind"):
        plan_from_drawing("zigzag", d, params, workspace)
    small = Workspace(x_mm=(0.0, 105.0), y_mm=(0.0, 200.0))
    with pytest.raises(PlanError, match="target"):
        plan_from_drawing("raster", d, params, small)
    text = describe_plan(grid, MotionModel())
    assert "36 probes" in text and "about" in text


def test_probe_settings_from_the_browser_are_checked_against_the_force_limit():
    base = ProbeSettings()
    ok = probe_settings(
        base, depth_limit_mm=5, force_threshold_n=2.0, feed_mm_s=0.5, force_limit_n=4.5
    )
    assert (ok.depth_limit_mm, ok.force_threshold_n, ok.feed_mm_s) == (5.0, 2.0, 0.5)
    with pytest.raises(ControlError, match="force limit"):
        probe_settings(
            base, depth_limit_mm=5, force_threshold_n=9.0, feed_mm_s=0.5, force_limit_n=4.5
        )
    with pytest.raises(ControlError, match="depth_limit"):
        probe_settings(
            base, depth_limit_mm=400, force_threshold_n=1, feed_mm_s=0.5, force_limit_n=4.5
        )
    with pytest.raises(ControlError):
        probe_settings(
            base, depth_limit_mm="x", force_threshold_n=1, feed_mm_s=0.5, force_limit_n=4.5
        )  # type: ignore[arg-type]


# -- scan state ---------------------------------------------------------------------------


def _trace(x: float, y: float, z_contact: float = 10.0) -> ProbeTrace:
    z = np.linspace(z_contact + 1, z_contact - 1, 50)
    force = np.clip((z_contact - z) * 2.0, 0, None)
    contact = int(np.argmax(force > 0.05))
    return ProbeTrace(
        x_mm=x,
        y_mm=y,
        time_s=np.linspace(0, 1, 50),
        tool_z_mm=z,
        force_n=force,
        adc_counts=np.zeros(50, np.int32),
        contact_index=contact,
        stop_index=49,
        stop_reason=StopReason.THRESHOLD,
        settings=ProbeSettings(),
    )


def _feed_spokes(state: ScanState, job_id: int = 1):
    roi = [
        (100 + 10 * math.cos(a), 100 + 10 * math.sin(a))
        for a in np.linspace(0, 2 * math.pi, 9)[:-1]
    ]
    plan = spokes(roi, n_spokes=8, step_mm=1.0, margin_mm=5.0)
    state.job_planned(job_id, "scan", plan, z_mm=10.0)
    state.apply(JobStateChanged(0.0, job_id, "running"))
    for index, (x, y) in enumerate(plan.targets):
        state.apply(ProbeStarted(0.0, job_id, index, float(x), float(y)))
        trace = _trace(float(x), float(y))
        state.apply(ProbeCompleted(0.0, job_id, index, float(x), float(y), trace, None, {"k": 1.0}))
        inside = math.hypot(x - 100, y - 100) < 8.0
        p = 0.95 if inside else 0.05
        state.apply(
            ProbeClassified(
                0.0, job_id, index, {"tpu": p, "pla": 1 - p}, "tpu" if inside else "pla"
            )
        )
        state.apply(Progress(0.0, job_id, index + 1, plan.probe_count, 1.0))
    state.apply(JobStateChanged(0.0, job_id, "completed"))
    return plan


def test_scan_state_follows_the_events_and_notifies_listeners():
    state = ScanState()
    seen: list[str] = []
    unsubscribe = state.subscribe(seen.append)
    plan = _feed_spokes(state)
    unsubscribe()
    probes, jobs = state.snapshot()
    assert len(probes) == plan.probe_count
    assert (
        jobs[1].state == "completed"
        and jobs[1].done == plan.probe_count
        and jobs[1].probing is None
    )
    assert state.classes == ("tpu", "pla")
    assert all(m.probabilities is not None for m in probes)
    assert probes[0].z_mm == pytest.approx(10.0, abs=0.1)
    assert {"jobs", "probes", "progress"} <= set(seen)
    assert state.plan_height(1) == pytest.approx(10.0, abs=0.1)


def test_the_probability_map_of_a_spokes_scan_finds_the_true_boundary():
    state = ScanState()
    _feed_spokes(state)
    pmap = state.probability_map("tpu")
    assert pmap is not None and pmap.method == "radial"
    assert pmap.boundary_mm, "no 0.5 level line"
    line = pmap.boundary_mm[0]
    radius = np.hypot(line[:, 0] - 100, line[:, 1] - 100)
    assert np.all(np.abs(radius - 8.0) < 1.0)  # between the probes at 7.x and 8.x mm
    assert np.allclose(line[:, 2], 10.0, atol=0.2)  # on the probed surface
    assert state.probability_map("tpu") is pmap  # cached until another probe arrives
    assert state.probability_map("nonexistent") is None


def test_the_console_map_leaves_out_a_misreading_a_probe_beside_it_contradicted():
    """A 1 mm grid of probes with a disc of TPU; one probe far from it read as TPU draws
    its own 0.5 line until two probes 0.5 mm either side of it read like its neighbours."""
    from app.recording.scan_state import ProbeMark, _probability_map

    def mark(k: int, x: float, y: float, p: float) -> ProbeMark:
        probabilities = {"tpu": p, "pla": 1.0 - p}
        return ProbeMark(1, k, x, y, 10.0, "threshold", {}, None, probabilities=probabilities)

    grid = [(float(x), float(y)) for x in range(90, 111) for y in range(90, 111)]
    marks = [
        mark(k, x, y, 0.9 if np.hypot(x - 100, y - 100) < 5 else 0.05)
        for k, (x, y) in enumerate(grid)
    ]
    wrong = grid.index((107.0, 107.0))
    marks[wrong] = mark(wrong, 107.0, 107.0, 0.95)
    alone = _probability_map("tpu", marks, None, 0.25)
    assert alone is not None and len(alone.boundary_mm) == 2  # the disc and an island
    beside = [*marks, mark(len(marks), 107.5, 107.0, 0.1), mark(len(marks) + 1, 106.5, 107.0, 0.1)]
    denied = _probability_map("tpu", beside, None, 0.25)
    assert denied is not None and len(denied.boundary_mm) == 1
    (line,) = denied.boundary_mm
    assert np.abs(np.hypot(line[:, 0] - 100, line[:, 1] - 100) - 5.0).max() < 1.0


def test_maps_need_an_area_and_level_lines_of_a_flat_map_are_empty():
    with pytest.raises(MapError, match="at least 3"):
        interpolated_map([[0, 0], [1, 1]], [0, 1])
    with pytest.raises(MapError, match="one line"):
        interpolated_map([[0, 0], [1, 1], [2, 2]], [0, 1, 0])
    grid = interpolated_map([[0, 0], [10, 0], [0, 10], [10, 10]], [0.2, 0.2, 0.2, 0.2], step_mm=1.0)
    assert level_lines(grid) == []
    assert np.isfinite(grid.values).all()
    spoke_list = spokes_from_plan([-1, 0, 0, 1, 1], [0, 1, 2, 1, 2], [0.0, 180.0], [1, 1, 0, 1, 0])
    radial = radial_grid_map((0.0, 0.0), spoke_list, step_mm=0.25)
    assert np.isnan(radial.values).any() and np.nanmax(radial.values) == pytest.approx(1.0)


# -- drawing helpers of the views ---------------------------------------------------------


def test_probability_colours_bar_and_map_mesh():
    rgb = probability_rgb([0.0, 0.5, 1.0, float("nan")])
    assert rgb[0, 2] > rgb[0, 0] and rgb[2, 0] > rgb[2, 2]  # blue for 0, red for 1
    assert tuple(rgb[3]) == (150, 150, 150)
    assert "P(tpu)" in colour_bar_html("tpu") and "&lt;b&gt;" in colour_bar_html("<b>")
    state = ScanState()
    _feed_spokes(state)
    pmap = state.probability_map("tpu")
    assert pmap is not None
    mesh = map_mesh(pmap)
    assert mesh is not None and len(mesh.faces) > 100
    assert mesh.vertices[:, 2].min() > 0.010  # lifted above the 10 mm surface (metres)


def test_spectrogram_image_stacks_both_microphones():
    rate = 48000.0
    t = np.arange(int(0.5 * rate)) / rate
    samples = np.column_stack([np.sin(2 * np.pi * 1000 * t), np.sin(2 * np.pi * 4000 * t)]).astype(
        np.float32
    )
    image = spectrogram_image(AudioClip(samples, rate, 0.0), height_px=64)
    assert image.shape == (64 * 2 + 2, image.shape[1], 3) and image.dtype == np.uint8
    # the brightest row of each half sits at its tone (1 kHz low in the top half)
    top, bottom = image[:64].sum(axis=(1, 2)), image[66:].sum(axis=(1, 2))
    assert np.argmax(top) > np.argmax(bottom)


def test_an_active_search_comes_from_the_drawing_and_needs_a_class():
    d = Drawing()
    _square(d, 20.0)
    d.close()
    params = PlanParameters(budget=30, boundary_class="tpu")
    plan = plan_from_drawing("active", d, params, Workspace(), classes=("pla", "tpu"))
    assert plan.kind == "active" and 0 < plan.probe_count <= 30
    assert describe_plan(plan, MotionModel()).startswith("active:")
    with pytest.raises(ControlError, match="needs a classifier"):
        plan_from_drawing("active", d, params, Workspace())
    with pytest.raises(ControlError, match="choose the class"):
        plan_from_drawing(
            "active", d, PlanParameters(boundary_class="fat"), Workspace(), classes=("pla", "tpu")
        )
    with pytest.raises(ControlError, match="budget must be between"):
        plan_from_drawing(
            "active",
            d,
            PlanParameters(budget=1, boundary_class="tpu"),
            Workspace(),
            classes=("tpu",),
        )


class _Motion:
    """The bench as the controller asks it: only its latched alarm."""

    def __init__(self) -> None:
        self.latched = None

    def alarm(self):
        return self.latched


class _RecordingWorker:
    """Stands in for the worker: keeps what was submitted."""

    def __init__(self) -> None:
        self.jobs: list[object] = []
        self.motion = _Motion()

    def submit(self, job: object) -> object:
        self.jobs.append(job)
        return job


def _session_jobs(session) -> list[int]:
    from app.recording.session import SessionReader

    reader = SessionReader(session.directory)
    try:
        return [job["id"] for job in reader.jobs()]
    finally:
        reader.close()


def test_every_plan_kind_is_capped_by_probe_count_and_estimated_time(tmp_path):
    from app.console.control import Controller
    from app.recording.session import Session

    session = Session.create(tmp_path / "session", {"bench": "sim"})
    worker = _RecordingWorker()
    controller = Controller(
        worker,  # type: ignore[arg-type]
        session,
        ScanState(),
        workspace=Workspace(),
        force_limit_n=4.5,
        max_probes=400,
        max_duration_s=900.0,
    )
    probe = ProbeSettings()
    roi = Drawing()
    _square(roi, 60.0)
    roi.close()
    line = Drawing()
    line.set_mode("polyline")
    for x, y in ((10, 10), (190, 10), (190, 190), (10, 190)):
        line.add((x, y, 5.0))
    try:
        fine = PlanParameters(n_spokes=64, spoke_step_mm=0.2, spacing_mm=0.2)
        spokes_plan = plan_from_drawing("spokes", roi, fine, Workspace())
        polyline_plan = plan_from_drawing("polyline", line, fine, Workspace())
        for plan in (spokes_plan, polyline_plan):
            assert plan.probe_count > 400
            with pytest.raises(ControlError) as refused:
                controller.run_scan(plan, probe)
            assert f"{plan.probe_count:,} probes" in str(refused.value)
            assert "at most 400" in str(refused.value) and "max_probes" in str(refused.value)
        # an active search's count is its budget
        active = plan_from_drawing(
            "active",
            roi,
            PlanParameters(budget=1000, boundary_class="tpu"),
            Workspace(),
            classes=("tpu",),
        )
        with pytest.raises(ControlError, match="1,000 probes"):
            controller.run_scan(active, probe)
        # a raster over the limit is refused before its targets are made
        with pytest.raises(ControlError, match="over the limit of 400"):
            plan_from_drawing(
                "raster", roi, PlanParameters(raster_step_mm=1.0), Workspace(), max_probes=400
            )
        # under the count but over the time: 300 probes of a slow plan
        slow = plan_from_drawing("raster", roi, PlanParameters(raster_step_mm=3.5), Workspace())
        assert slow.probe_count <= 400 and slow.estimated_duration_s(controller.motion_model) > 900
        with pytest.raises(ControlError, match=r"about \d+\.\d h; one job may take at most 0.25 h"):
            controller.run_scan(slow, probe)
        assert worker.jobs == [] and _session_jobs(session) == []  # nothing queued or recorded
        small = plan_from_drawing("raster", roi, PlanParameters(raster_step_mm=20.0), Workspace())
        job_id = controller.run_scan(small, probe)
        assert _session_jobs(session) == [job_id] and len(worker.jobs) == 1
    finally:
        session.close()


def test_run_twice_queues_one_job_and_run_in_alarm_says_press_home(tmp_path):
    """A double click on Run queues the plan once (the second is refused while the first
    is queued or running); with no job running and an alarm latched, Run says to press
    Home instead of queueing a job that would fail at once."""
    from app.console.control import Controller
    from app.recording.session import Session
    from hardware.interfaces import AlarmState

    session = Session.create(tmp_path / "session", {"bench": "sim"})
    worker = _RecordingWorker()
    state = ScanState()
    controller = Controller(
        worker,  # type: ignore[arg-type]
        session,
        state,
        workspace=Workspace(),
        force_limit_n=4.5,
    )
    roi = Drawing()
    _square(roi, 60.0)
    roi.close()
    plan = plan_from_drawing("raster", roi, PlanParameters(raster_step_mm=20.0), Workspace())
    try:
        worker.motion.latched = AlarmState("estop", "E-stop pressed", 0.0)
        with pytest.raises(ControlError, match=r"in alarm \(E-stop pressed\): press Home"):
            controller.run_scan(plan, ProbeSettings())
        assert worker.jobs == []
        worker.motion.latched = None
        first = controller.run_scan(plan, ProbeSettings())
        with pytest.raises(ControlError, match=f"already queued as job {first}"):
            controller.run_scan(plan, ProbeSettings())
        other = plan_from_drawing("raster", roi, PlanParameters(raster_step_mm=15.0), Workspace())
        controller.run_scan(other, ProbeSettings())  # another plan queues behind it
        assert len(worker.jobs) == 2 and len(_session_jobs(session)) == 2
    finally:
        session.close()


def test_settings_that_would_trip_the_force_limit_on_the_stiffest_sample_are_warned_of(tmp_path):
    """The issue's 4.4 N at 10 mm/s on PLA 15 %: the warning says the peak, the limit and
    a feed that would not trip it; the simulated bench's probes agree: the warned
    settings trip it, the suggested feed does not."""
    from app.bench.build import build_bench
    from app.bench.config import SimBenchConfig
    from app.console.control import Controller
    from app.recording.scan import motion_model_of, stiffest_sample
    from app.recording.session import Session

    bench = build_bench(SimBenchConfig(scene="materials"))
    name, k = stiffest_sample(bench)
    assert name == "pla15" and 20.0 < k < 30.39  # PLA 15 % in series with the frame
    session = Session.create(tmp_path / "session", {"bench": "sim"})
    controller = Controller(
        _RecordingWorker(),  # type: ignore[arg-type]
        session,
        ScanState(),
        workspace=Workspace(),
        force_limit_n=4.5,
        motion_model_for=lambda probe, _z: motion_model_of(bench, probe),
        stiffest=(name, k),
    )
    try:
        assert controller.force_warning(ProbeSettings()) == ""
        fast = ProbeSettings(feed_mm_s=10.0, force_threshold_n=2.0)
        warning = controller.force_warning(fast)
        assert "on pla15" in warning and "over the force limit of 4.5 N" in warning
        safe = float(warning.split("use a feed under ")[1].split(" mm/s")[0])
        assert 0.5 < safe < 10.0
        sim = bench.motion
        sim.home()
        x, y = sim.scene.sample("pla15").center_xy_mm
        peaks = {}
        for feed in (10.0, safe):
            sim.move_to(x, y, sim.safe_z_mm)
            trace = sim.probe(ProbeSettings(feed_mm_s=feed, force_threshold_n=2.0))
            peaks[feed] = (trace.stop_reason.value, float(np.max(trace.force_n)))
            if sim.alarm() is not None:
                sim.relieve()
                sim.unlock()
                sim.home()
        assert peaks[10.0][0] == "force_limit", peaks
        assert peaks[safe][0] == "threshold" and peaks[safe][1] < 4.5, peaks
        # stacked samples share a centre: each one's own material counts (the base)
        stacked = build_bench(SimBenchConfig(scene="concentric"))
        try:
            assert stiffest_sample(stacked)[0] == "base"
            assert stiffest_sample(stacked)[1] == pytest.approx(k, rel=0.05)
        finally:
            stacked.close()
    finally:
        session.close()
        bench.close()
