"""The active boundary search: budget, ROI and workspace, no repeats, determinism, saving
and resuming, the plug-in door, and a run through the worker on the simulated bench."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import Point, Polygon

from analysis.active import (
    ACQUISITIONS,
    SURROGATES,
    ActivePlan,
    GaussianProcessSurrogate,
    active,
    register_surrogate,
)
from analysis.planning import PLAN_CLASSES, Plan, PlanError, Workspace, build_plan

ROOT = Path(__file__).resolve().parents[1]


def disc_oracle(center=(100.0, 100.0), radius=8.0):
    """P(inner) as a classifier might give it: high inside a disc, low outside."""

    def probabilities(x: float, y: float) -> dict[str, float]:
        inside = math.hypot(x - center[0], y - center[1]) < radius
        p = 0.92 if inside else 0.05
        return {"inner": p, "outer": 1.0 - p}

    return probabilities


def drive(plan: Plan, oracle, *, limit: int = 10_000) -> list[tuple[float, float]]:
    """Run the step protocol to the end, answering each target with the oracle."""
    steps = plan.steps()
    visited = [next(steps)]
    try:
        while len(visited) < limit:
            target = visited[-1]
            visited.append(steps.send({"probabilities": oracle(*target)}))
    except StopIteration:
        pass
    return visited


SQUARE = [(90.0, 90.0), (110.0, 90.0), (110.0, 110.0), (90.0, 110.0)]


def test_it_is_registered_and_builds_by_name():
    plan = build_plan("active", roi_xy_mm=SQUARE, class_name="inner", budget=15)
    assert isinstance(plan, ActivePlan) and PLAN_CLASSES["active"] is ActivePlan
    assert plan.probe_count == 15 and plan.targets.shape == (0, 2)
    assert plan.estimated_duration_s() > 15 * 3.7
    with pytest.raises(PlanError, match="budget must be an integer >= 1"):
        active(SQUARE, "inner", budget=0)
    with pytest.raises(PlanError, match="unknown surrogate 'kriging'"):
        active(SQUARE, "inner", surrogate="kriging")
    with pytest.raises(PlanError, match="self-intersecting"):
        active([(0, 0), (10, 10), (10, 0), (0, 10)], "inner")


def test_it_stops_at_its_budget_and_earlier_at_its_tolerance():
    plan = active(SQUARE, "inner", budget=25, initial_probes=8)
    assert len(drive(plan, disc_oracle())) == 25
    search = plan.search()
    steps = search.steps()
    target = next(steps)
    count = 1
    with pytest.raises(StopIteration):
        while True:
            target = steps.send({"probabilities": disc_oracle()(*target)})
            count += 1
    assert count == 25 and search.stop_reason == "budget"
    assert math.isfinite(search.uncertainty_mm)

    loose = active(SQUARE, "inner", budget=25, initial_probes=8, tolerance_mm=1e6)
    assert len(drive(loose, disc_oracle())) == 8  # stops right after the initial design
    search = loose.search()
    steps = search.steps()
    target = next(steps)
    with pytest.raises(StopIteration):
        while True:
            target = steps.send({"probabilities": disc_oracle()(*target)})
    assert search.stop_reason == "tolerance" and len(search.points) == 8


@pytest.mark.parametrize("acquisition", ACQUISITIONS)
def test_it_never_leaves_the_roi_or_the_workspace_and_never_repeats_a_point(acquisition):
    # a non-convex ROI that sticks out of the workspace on the left
    roi = [(-6.0, 20.0), (14.0, 20.0), (14.0, 26.0), (4.0, 26.0), (4.0, 34.0), (-6.0, 34.0)]
    workspace = Workspace(x_mm=(0.0, 200.0), y_mm=(0.0, 200.0))
    plan = active(
        roi,
        "inner",
        budget=60,
        initial_probes=6,
        workspace=workspace,
        seed=3,
        acquisition=acquisition,
    )
    visited = np.array(drive(plan, disc_oracle(center=(4.0, 26.0), radius=4.0)))
    assert visited.shape == (60, 2)
    polygon = Polygon(roi).buffer(1e-9)
    assert all(polygon.covers(Point(x, y)) for x, y in visited)
    assert visited[:, 0].min() >= 0.0 and visited[:, 1].min() >= 0.0
    steps = visited * 320.0
    assert np.allclose(steps, np.round(steps), atol=1e-6)  # on the stage resolution
    gaps = np.hypot(*(visited[:, None, :] - visited[None, :, :]).transpose(2, 0, 1))
    gaps[np.diag_indices_from(gaps)] = np.inf
    assert gaps.min() >= plan.config.min_spacing_mm - 1e-9
    plan.validate(workspace)
    with pytest.raises(PlanError, match="outside the workspace"):
        plan.validate(Workspace(x_mm=(2.0, 200.0)))


def test_an_roi_outside_the_workspace_is_refused():
    with pytest.raises(PlanError, match="outside the workspace"):
        active([(210, 10), (220, 10), (220, 20)], "inner")


@pytest.mark.parametrize("acquisition", ACQUISITIONS)
def test_the_same_seed_gives_the_same_sequence_and_another_seed_another(acquisition):
    def run(seed: int) -> list[tuple[float, float]]:
        plan = active(SQUARE, "inner", budget=30, seed=seed, acquisition=acquisition)
        return drive(plan, disc_oracle())

    one, two, other = run(5), run(5), run(6)
    assert len(one) == 30
    assert one == two
    assert one != other


def test_it_concentrates_on_the_boundary():
    visited = np.array(drive(active(SQUARE, "inner", budget=60, initial_probes=8), disc_oracle()))
    adaptive = np.abs(np.hypot(*(visited[8:] - 100.0).T) - 8.0)
    assert np.median(adaptive) < 2.0  # most choices lie near the radius-8 circle


def step_oracle(inside):
    """P = 1 where ``inside(x, y)``, else 0: a perfectly step-like classifier."""

    def probabilities(x: float, y: float) -> dict[str, float]:
        p = 1.0 if inside(x, y) else 0.0
        return {"inner": p, "outer": 1.0 - p}

    return probabilities


def run_search(plan: ActivePlan, oracle):
    """Drive a fresh search to its end; the search (its state) and the probes' results."""
    search = plan.search()
    steps = search.steps()
    points, results = [], []
    try:
        target = next(steps)
        while True:
            points.append(target)
            results.append(oracle(*target))
            target = steps.send({"probabilities": results[-1]})
    except StopIteration:
        pass
    return search, np.array(points), results


def test_tracing_follows_a_circle_all_the_way_round():
    from analysis.maps import estimate_boundary, region_errors

    oracle = step_oracle(lambda x, y: math.hypot(x - 100.0, y - 100.0) < 8.0)
    plan = active(SQUARE, "inner", budget=80, initial_probes=8, seed=1)
    assert plan.config.acquisition == "trace"  # the default
    search, points, results = run_search(plan, oracle)
    assert points.shape == (80, 2) and search.stop_reason == "budget"
    crossings = np.array(search.crossings)
    radii = np.hypot(*(crossings - 100.0).T)
    width = plan.config.trace_width_mm
    assert np.abs(radii - 8.0).max() <= width  # every station brackets the circle
    angles = np.sort(np.arctan2(crossings[:, 1] - 100.0, crossings[:, 0] - 100.0))
    gaps = np.diff(np.concatenate([angles, angles[:1] + 2 * math.pi]))
    assert gaps.max() * 8.0 < 2.0 * plan.config.trace_step_mm  # closed: no stretch left out
    assert len(search.station_probes) >= 2 * math.pi * 8.0 / (1.5 * plan.config.trace_step_mm)
    estimate = estimate_boundary(points, results, class_name="inner", roi_xy_mm=SQUARE)
    errors = region_errors(
        estimate.regions["inner"], Point(100.0, 100.0).buffer(8.0, 256), Polygon(SQUARE)
    )
    assert errors.mean_mm < 0.25 and errors.hausdorff_mm < 1.0
    # while it traced, every probe was close to the circle
    traced = np.abs(np.hypot(*(points[8 : 8 + sum(search.station_probes)] - 100.0).T) - 8.0)
    assert np.percentile(traced, 90) < 2.0 * width


def test_once_traced_it_measures_the_boundary_halfway_between_its_stations():
    from analysis.maps import estimate_boundary, region_errors

    oracle = step_oracle(lambda x, y: math.hypot(x - 100.0, y - 100.0) < 8.0)
    plan = active(SQUARE, "inner", budget=110, initial_probes=8, seed=1)
    search, points, results = run_search(plan, oracle)
    ((path, closed),) = search._paths
    assert closed and search.refined_from is not None and search.refined_from < 90
    angle = lambda c: np.arctan2(c[:, 1] - 100.0, c[:, 0] - 100.0)  # noqa: E731
    traced = np.sort(angle(np.array([search.crossings[i] for i in path])))
    refined = np.array(search.crossings[len(path) :])
    assert len(refined) >= 0.8 * len(path)
    width = plan.config.trace_width_mm
    assert np.abs(np.hypot(*(refined - 100.0).T) - 8.0).max() <= width
    # one new crossing in each gap between the trace's stations, near its middle
    slot = np.searchsorted(traced, angle(refined)) % len(traced)
    assert len(set(slot.tolist())) == len(refined)
    gaps = np.diff(np.concatenate([traced, traced[:1] + 2 * math.pi]))
    middle = traced[slot - 1] + gaps[slot - 1] / 2.0
    off = np.angle(np.exp(1j * (angle(refined) - middle)))
    assert np.abs(off).max() < gaps.max() / 4.0

    def mean_error(n: int) -> float:
        estimate = estimate_boundary(points[:n], results[:n], class_name="inner", roi_xy_mm=SQUARE)
        circle = Point(100.0, 100.0).buffer(8.0, 256)
        return region_errors(estimate.regions["inner"], circle, Polygon(SQUARE)).mean_mm

    assert mean_error(len(points)) < 0.8 * mean_error(search.refined_from)


def test_tracing_a_boundary_across_the_roi_runs_to_both_edges_and_stays_inside():
    # a straight, slanted border crossing the square from bottom to top
    oracle = step_oracle(lambda x, y: x < 100.0 + 0.3 * (y - 100.0))
    plan = active(SQUARE, "inner", budget=60, initial_probes=8, seed=2)
    search, points, _ = run_search(plan, oracle)
    polygon = Polygon(SQUARE).buffer(1e-9)
    assert all(polygon.covers(Point(x, y)) for x, y in points)
    crossings = np.array(search.crossings)
    offsets = crossings[:, 0] - (100.0 + 0.3 * (crossings[:, 1] - 100.0))
    assert np.abs(offsets).max() <= plan.config.trace_width_mm
    step = plan.config.trace_step_mm
    assert crossings[:, 1].min() < 90.0 + step and crossings[:, 1].max() > 110.0 - step


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_where_the_boundary_leaves_the_roi_the_trace_measures_it_on_the_edge(seed):
    from analysis.maps import estimate_boundary, region_errors

    # the slanted border leaves the square through its bottom and top edges
    oracle = step_oracle(lambda x, y: x < 100.0 + 0.3 * (y - 100.0))
    plan = active(SQUARE, "inner", budget=60, initial_probes=8, seed=seed)
    search, points, results = run_search(plan, oracle)
    width = plan.config.trace_width_mm
    crossings = np.array(search.crossings)
    for edge_y in (90.0, 110.0):
        on_edge = crossings[np.abs(crossings[:, 1] - edge_y) < 1e-6]
        assert on_edge.shape[0] == 1  # one last station, along the edge itself
        assert abs(on_edge[0, 0] - (100.0 + 0.3 * (edge_y - 100.0))) <= width / 2.0
    # so the estimate does not wander along the edge between sparse probes there
    estimate = estimate_boundary(points, results, class_name="inner", roi_xy_mm=SQUARE)
    truth = Polygon([(90.0, 90.0), (97.0, 90.0), (103.0, 110.0), (90.0, 110.0)])
    errors = region_errors(estimate.regions["inner"], truth, Polygon(SQUARE))
    assert errors.hausdorff_mm <= width and errors.mean_mm < 0.15


def test_a_short_budget_spaces_the_stations_out_to_close_the_trace():
    oracle = step_oracle(lambda x, y: math.hypot(x - 100.0, y - 100.0) < 8.0)
    roomy = run_search(active(SQUARE, "inner", budget=120, initial_probes=8), oracle)[0]
    short = run_search(active(SQUARE, "inner", budget=40, initial_probes=8), oracle)[0]
    assert short.stop_reason == "budget"
    spacing = {}
    for name, search in (("roomy", roomy), ("short", short)):
        crossings = np.array(search.crossings)
        steps = np.hypot(*np.diff(crossings, axis=0).T)
        spacing[name] = float(np.median(steps))
    assert spacing["short"] > 1.2 * spacing["roomy"]
    angles = np.sort(np.arctan2(*(np.array(short.crossings) - 100.0).T[::-1]))
    gaps = np.diff(np.concatenate([angles, angles[:1] + 2 * math.pi]))
    assert gaps.max() < math.pi / 2  # round (nearly) the whole circle within 40 probes


def test_a_trace_replayed_from_recorded_results_continues_where_it_stopped():
    oracle = step_oracle(lambda x, y: math.hypot(x - 100.0, y - 100.0) < 8.0)
    plan = active(SQUARE, "inner", budget=50, initial_probes=8, seed=4)
    full = drive(plan, oracle)
    steps = Plan.from_dict(json.loads(json.dumps(plan.to_dict()))).steps()
    target = next(steps)
    for done in range(31):  # mid-trace
        assert target == full[done]
        target = steps.send({"probabilities": oracle(*target)})
    assert target == full[31]


def test_a_saved_plan_rebuilt_mid_run_continues_with_the_same_targets():
    plan = active(SQUARE, "inner", budget=30, initial_probes=6, seed=2)
    full = drive(plan, disc_oracle())
    saved = json.loads(json.dumps(plan.to_dict()))
    rebuilt = Plan.from_dict(saved)
    assert isinstance(rebuilt, ActivePlan) and rebuilt == plan
    steps = rebuilt.steps()
    target = next(steps)
    for done in range(17):  # replay the first 17 results, as a resumed job does
        assert target == full[done]
        target = steps.send({"probabilities": disc_oracle()(*target)})
    assert target == full[17]
    rest = [target]
    try:
        while True:
            rest.append(steps.send({"probabilities": disc_oracle()(*rest[-1])}))
    except StopIteration:
        pass
    assert rest == full[17:]


def test_recorded_positions_and_unclassified_probes():
    plan = active(SQUARE, "inner", budget=12, initial_probes=6)
    search = plan.search()
    steps = search.steps()
    target = next(steps)
    target = steps.send({"probabilities": None})  # no contact: still counted, never repeated
    target = steps.send({"probabilities": disc_oracle()(*target), "x_mm": 95.0, "y_mm": 95.0})
    assert search.values[0] is None and search.points[1] == (95.0, 95.0)
    with pytest.raises(PlanError, match=r"no class 'inner' \(its classes: a, b\)"):
        steps.send({"probabilities": {"a": 0.5, "b": 0.5}})
    unclassified = active(SQUARE, "inner", budget=12, initial_probes=3).steps()
    next(unclassified)
    with pytest.raises(PlanError, match="needs a model"):
        for _ in range(3):
            unclassified.send({"probabilities": None})


def test_the_gaussian_process_fits_its_data_and_is_unsure_far_from_it():
    gp = GaussianProcessSurrogate()
    x = np.array([[0.0, 0.0], [1.0, 0.0], [10.0, 0.0]])
    gp.fit(x, np.array([0.9, 0.9, 0.1]))
    mean, std = gp.predict(np.array([[0.5, 0.0], [10.0, 0.0], [60.0, 60.0]]))
    assert mean[0] > 0.8 and mean[1] < 0.2 and abs(mean[2] - 0.5) < 1e-3
    assert std[0] < 0.1 and std[2] > 0.49


def test_a_registered_surrogate_is_used_by_name():
    calls: list[int] = []

    @register_surrogate("test_flat")
    class Flat:
        def __init__(self, bias: float = 0.0) -> None:
            self.bias = bias

        def fit(self, points_xy_mm, values) -> None:
            calls.append(len(values))

        def predict(self, points_xy_mm):
            n = len(points_xy_mm)
            return np.full(n, 0.5 + self.bias), np.full(n, 0.1)

    try:
        plan = active(
            SQUARE,
            "inner",
            budget=10,
            initial_probes=4,
            surrogate="test_flat",
            surrogate_params={"bias": 0.0},
        )
        assert Plan.from_dict(plan.to_dict()).config.surrogate == "test_flat"
        assert len(drive(plan, disc_oracle())) == 10
        assert calls == list(range(4, 11))
    finally:
        SURROGATES.pop("test_flat", None)


PLUGIN = '''
"""A lab's own plan kind, registered from outside the project."""
import numpy as np
from analysis.planning import Plan, register_plan, register_plan_class


@register_plan_class("lab_cross")
class CrossPlan(Plan):
    def steps(self):
        x, y = self.params["center_xy_mm"]
        step = self.params["step_mm"]
        result = yield (x, y)
        while result is not None and result.get("stiffness", 0.0) < 1.0:
            x += step
            result = yield (x, y)


@register_plan("lab_cross")
def lab_cross(center_xy_mm, step_mm=1.0):
    return CrossPlan(kind="lab_cross", params={"center_xy_mm": list(center_xy_mm),
                     "step_mm": step_mm})
'''

CHECK = """
import json, sys
from analysis.planning import Plan, build_plan
plan = build_plan("lab_cross", center_xy_mm=(10.0, 20.0), step_mm=2.0)
again = Plan.from_dict(json.loads(json.dumps(plan.to_dict())))
steps = again.steps()
seen = [next(steps), steps.send({"stiffness": 0.2}), steps.send({"stiffness": 0.5})]
try:
    steps.send({"stiffness": 3.0})
except StopIteration:
    seen.append("stop")
print(json.dumps([type(again).__name__, seen]))
"""


@pytest.mark.parametrize("door", ["entry_point", "environment"])
def test_a_plan_kind_from_outside_the_project_is_found_by_build_plan_and_from_dict(tmp_path, door):
    (tmp_path / "mylab_plans.py").write_text(textwrap.dedent(PLUGIN))
    env = {"PYTHONPATH": f"{tmp_path}:{ROOT}", "PATH": "/usr/bin:/bin"}
    if door == "entry_point":
        info = tmp_path / "mylab_plans-0.1.dist-info"
        info.mkdir()
        (info / "METADATA").write_text("Metadata-Version: 2.1\nName: mylab-plans\nVersion: 0.1\n")
        (info / "entry_points.txt").write_text("[delineate.plans]\ncross = mylab_plans\n")
    else:
        env["DELINEATE_PLUGINS"] = "mylab_plans"
    out = subprocess.run(
        [sys.executable, "-c", CHECK], capture_output=True, text=True, env=env, timeout=60
    )
    assert out.returncode == 0, out.stderr
    name, seen = json.loads(out.stdout)
    assert name == "CrossPlan"
    assert seen == [[10.0, 20.0], [12.0, 20.0], [14.0, 20.0], "stop"]


def test_a_saved_plan_of_a_kind_nobody_registered_is_refused_not_run_empty():
    with pytest.raises(PlanError, match="saved plan of unknown kind 'zigzag'"):
        Plan.from_dict({"kind": "zigzag", "params": {}, "targets": []})
    static = Plan.from_dict({"kind": "custom", "params": {}, "targets": [[1.0, 2.0]]})
    assert type(static) is Plan  # a static plan of any name still runs its targets


# -- through the worker on the simulated bench ----------------------------------------------


def test_an_active_scan_runs_through_the_worker_into_a_session_and_resumes(
    tmp_path, concentric_model
):
    from app.recording.bus import EventBus, ProbeClassified, Progress
    from app.recording.jobs import Job, JobSpec, JobState, SessionWriter, Worker
    from app.recording.scan import recorded_results
    from app.recording.session import Session, SessionReader
    from hardware.sim.bench import SimBench

    roi = [(108.0, 94.0), (120.0, 94.0), (120.0, 106.0), (108.0, 106.0)]  # across the TPU edge
    plan = active(roi, "tpu", budget=10, initial_probes=5, seed=1)
    spec = JobSpec(plan=plan.to_dict())
    bench = SimBench("concentric", seed=0, realtime=False)
    session = Session.create(tmp_path / "s", {"scene": "concentric"})
    job_id = session.add_job("scan", spec.to_dict())
    bus = EventBus()
    writer = SessionWriter(session, bus)
    events: list = []
    bus.subscribe(events.append)
    worker = Worker(bench, bench.audio, bus, model=concentric_model)
    job = worker.submit(Job(id=job_id, spec=spec))
    assert job.wait(120) == JobState.COMPLETED, job.message
    worker.shutdown()
    writer.close()

    probes = SessionReader(session.directory).probes(job_id)
    assert [p["index"] for p in probes] == list(range(10))
    assert all(p["prediction"] is not None for p in probes)
    assert len([e for e in events if isinstance(e, ProbeClassified)]) == 10
    # one at the start (the estimate of the whole), then one per probe
    assert [e.total for e in events if isinstance(e, Progress)] == [10] * 11
    where = np.array([(p["x_mm"], p["y_mm"]) for p in probes])
    assert all(Polygon(roi).buffer(1e-6).covers(Point(x, y)) for x, y in where)
    assert np.unique(np.round(where * 320), axis=0).shape[0] == 10

    # the recorded results replayed into the saved plan lead to the recorded targets
    results = recorded_results(session, job_id)
    assert results[0]["probabilities"] == probes[0]["prediction"]["probabilities"]
    steps = Plan.from_dict(job.spec.plan).steps()
    target = next(steps)
    for k in range(6):
        assert np.allclose(target, where[k], atol=1e-6)
        target = steps.send(results[k])
    assert np.allclose(target, where[6], atol=1e-6)

    # a resumed job (from target 6) replays 6 results and probes where the first run did
    again = session.add_job("scan", spec.to_dict())
    bus2 = EventBus()
    writer2 = SessionWriter(session, bus2)
    bench2 = SimBench("concentric", seed=4)
    worker2 = Worker(bench2, bench2.audio, bus2, model=concentric_model)
    resumed = worker2.submit(Job(id=again, spec=spec, start_index=6, replay_results=results[:6]))
    assert resumed.wait(120) == JobState.COMPLETED, resumed.message
    worker2.shutdown()
    writer2.close()
    first = SessionReader(session.directory).probes(again)
    assert [p["index"] for p in first] == [6, 7, 8, 9]
    assert np.allclose((first[0]["x_mm"], first[0]["y_mm"]), where[6], atol=1e-6)
    session.close()


def test_probes_that_tell_nothing_do_not_draw_the_search_back():
    oracle = disc_oracle()

    def with_a_hole(x: float, y: float):
        if math.hypot(x - 108.0, y - 100.0) < 1.5:  # no contact on this part of the edge
            return None
        return oracle(x, y)

    visited = np.array(drive(active(SQUARE, "inner", budget=60, initial_probes=8), with_a_hole))
    in_hole = np.hypot(visited[:, 0] - 108.0, visited[:, 1] - 100.0) < 1.5
    assert in_hole.sum() <= 4


def test_the_result_carries_the_classification_and_a_failing_model_still_stores_first(tmp_path):
    from analysis.planning import register_plan_class
    from app.recording.bus import EventBus
    from app.recording.jobs import Job, JobSpec, JobState, SessionWriter, Worker
    from app.recording.session import Session, SessionReader
    from hardware.sim.bench import SimBench

    seen: list = []

    @register_plan_class("test_recording")
    class Recording(Plan):
        def steps(self):
            seen.append((yield (100.0, 100.0)))

    class Flaky:
        def __init__(self) -> None:
            self.classes = ["a", "b"]
            self.calls = 0

        def predict_proba(self, rows):
            self.calls += 1
            if self.calls > 1:
                raise RuntimeError("model broke")
            return np.array([[0.25, 0.75]])

    bench = SimBench("concentric", seed=0)
    session = Session.create(tmp_path / "s", {})
    bus = EventBus()
    writer = SessionWriter(session, bus)
    worker = Worker(bench, bench.audio, bus, model=Flaky())
    spec = JobSpec(plan={"kind": "test_recording", "params": {}, "targets": []})
    try:
        ok = session.add_job("scan", spec.to_dict())
        assert worker.submit(Job(id=ok, spec=spec)).wait(60) == JobState.COMPLETED
        broken = session.add_job("scan", spec.to_dict())
        failed = worker.submit(Job(id=broken, spec=spec))
        assert failed.wait(60) == JobState.FAILED and "model broke" in failed.message
    finally:
        PLAN_CLASSES.pop("test_recording", None)
        worker.shutdown()
        writer.close()
    result = seen[0]
    assert result["probabilities"] == {"a": 0.25, "b": 0.75}
    assert (result["x_mm"], result["y_mm"]) == (100.0, 100.0) and result["features"]
    reader = SessionReader(session.directory)
    assert len(reader.probes(ok)) == 1 and len(reader.probes(broken)) == 1  # stored first
    assert reader.probes(ok)[0]["prediction"]["predicted"] == "b"
    session.close()


def test_the_scan_command_refuses_a_bad_active_roi_before_training_anything(tmp_path):
    exe = str(Path(sys.executable).with_name("delineate"))
    args = ["scan", "--plan", "active", "--scene", "concentric", "--session", str(tmp_path / "s")]
    out = subprocess.run(
        [exe, *args, "--vertices", "300", "0", "310", "0", "310", "10"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 2
    assert "active: the ROI lies outside the workspace" in out.stderr
    assert "training" not in out.stderr and not (tmp_path / "s").exists()
    out = subprocess.run([exe, *args], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "needs --vertices" in out.stderr


def _disc_errors(points, results):
    from analysis.maps import estimate_boundary, region_errors

    estimate = estimate_boundary(points, results, class_name="inner", roi_xy_mm=SQUARE)
    truth = Point(100.0, 100.0).buffer(8.0, 256)
    return estimate.regions["inner"], region_errors(
        estimate.regions["inner"], truth, Polygon(SQUARE)
    )


def test_a_probe_read_wrongly_moves_the_estimate_only_within_its_neighbourhood():
    from scipy.spatial import Delaunay

    plan = active(SQUARE, "inner", budget=80, initial_probes=8, seed=1)
    inside = lambda x, y: math.hypot(x - 100.0, y - 100.0) < 8.0  # noqa: E731
    _, points, results = run_search(plan, step_oracle(inside))
    clean, _ = _disc_errors(points, results)
    near = np.flatnonzero(np.abs(np.hypot(*(points - 100.0).T) - 8.0) < 1.0)
    triangles = Delaunay(points).simplices
    for k in near[::7]:
        wrong = list(results)
        p = 1.0 - wrong[k]["inner"]
        wrong[k] = {"inner": p, "outer": 1.0 - p}
        moved, _ = _disc_errors(points, wrong)
        changed = clean.symmetric_difference(moved)
        star = np.unique(triangles[(triangles == k).any(axis=1)])
        reach = np.hypot(*(points[star] - points[k]).T).max()  # its triangles' extent
        assert changed.is_empty or Point(points[k]).buffer(reach + 0.3).contains(changed)


@pytest.mark.parametrize("seed", [1, 2])
def test_a_probe_read_wrongly_near_the_boundary_does_not_derail_the_search(seed):
    """One misread probe (the k-th within 1 mm of the circle): the search still goes
    round, and the boundary it finds is barely worse than without the misreading."""
    inside = lambda x, y: math.hypot(x - 100.0, y - 100.0) < 8.0  # noqa: E731
    plan = active(SQUARE, "inner", budget=80, initial_probes=8, seed=seed)
    _, points, results = run_search(plan, step_oracle(inside))
    _, clean = _disc_errors(points, results)
    for k_wrong in (2, 10, 20):
        seen = [0]

        def misreading(x: float, y: float, k_wrong=k_wrong, seen=seen) -> dict[str, float]:
            p = 1.0 if inside(x, y) else 0.0
            if abs(math.hypot(x - 100.0, y - 100.0) - 8.0) < 1.0:
                seen[0] += 1
                if seen[0] == k_wrong:
                    p = 1.0 - p
            return {"inner": p, "outer": 1.0 - p}

        search, points, results = run_search(plan, misreading)
        region, errors = _disc_errors(points, results)
        assert seen[0] >= k_wrong and search.stop_reason == "budget"
        assert region.geom_type == "Polygon"  # one disc, no island around the misreading
        assert errors.mean_mm < clean.mean_mm + 0.1 and errors.hausdorff_mm < 1.5


@pytest.mark.parametrize("seed", [1, 2])
def test_a_probe_read_wrongly_far_from_the_boundary_is_probed_again_and_outvoted(seed):
    """One probe of the initial design read wrongly, over 5 mm from the circle in a
    40 mm square: the search probes again on either side of it, both re-probes side
    with the neighbours, and the first is left out of the surrogate and of the estimate.
    Without that, the search traces a small island around it and the estimate keeps it."""
    from analysis.maps import estimate_boundary, region_errors

    big = [(80.0, 80.0), (120.0, 80.0), (120.0, 120.0), (80.0, 120.0)]
    inside = lambda x, y: math.hypot(x - 100.0, y - 100.0) < 8.0  # noqa: E731
    truth = Point(100.0, 100.0).buffer(8.0, 256)
    plan = active(big, "inner", budget=100, initial_probes=12, seed=seed)
    _, points, results = run_search(plan, step_oracle(inside))
    gaps = np.abs(np.hypot(*(np.array(points[:12]) - 100.0).T) - 8.0)
    far = np.flatnonzero(gaps > 5.0)
    assert far.size >= 3
    for k_wrong in far[[0, 2]]:
        seen = [0]

        def misreading(x: float, y: float, k_wrong=k_wrong, seen=seen) -> dict[str, float]:
            p = 1.0 if inside(x, y) else 0.0
            if seen[0] == k_wrong:
                p = 1.0 - p
            seen[0] += 1
            return {"inner": p, "outer": 1.0 - p}

        search, points, results = run_search(plan, misreading)
        assert search.stop_reason == "budget" and search.outvoted() == [k_wrong]
        gaps = [np.hypot(*np.subtract(points[c], points[k_wrong])) for c in search.confirmations]
        beside = [c for c, gap in zip(search.confirmations, gaps) if gap <= 0.6]
        assert len(beside) == 2
        assert all(results[b]["inner"] != results[k_wrong]["inner"] for b in beside)
        estimate = estimate_boundary(points, results, class_name="inner", roi_xy_mm=big)
        assert estimate.outvoted == (k_wrong,)
        region = estimate.regions["inner"]
        errors = region_errors(region, truth, Polygon(big))
        assert region.geom_type == "Polygon" and errors.hausdorff_mm < 1.5  # no island
