"""A session as one MCAP recording, read back by readers nobody here wrote: the ``mcap``
library with the mcap project's protobuf decoder, and rerun's MCAP reader."""

from __future__ import annotations

import json
import math
import shutil
import sqlite3
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from analysis.geometry import deproject, transform_points
from analysis.planning import spokes
from app.bench.build import build_bench
from app.bench.config import SimBenchConfig
from app.recording.export.mcap import export_mcap
from app.recording.jobs import JobSpec
from app.recording.scan import start_scan
from app.recording.session import Session, SessionReader

pytestmark = pytest.mark.xdist_group("export_mcap")  # one recorded session for all

EXE = str(Path(sys.executable).with_name("delineate"))
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory, concentric_model_path) -> Path:
    """A classified spokes scan of the concentric stack with a keyframe (kept pristine:
    copy it to change it)."""
    root = tmp_path_factory.mktemp("mcap")
    bench = build_bench(SimBenchConfig(scene="concentric"))
    bench.stage_from_camera = bench.camera.stage_from_camera  # type: ignore[attr-defined]
    roi = [
        (100 + 12 * math.cos(a), 100 + 12 * math.sin(a))
        for a in np.linspace(0, 2 * math.pi, 6)[:-1]
    ]
    plan = spokes(roi, n_spokes=5, step_mm=2.0, margin_mm=4.0)  # across the TPU disc (r 14 mm)
    spec = JobSpec(plan=plan.to_dict(), model=str(concentric_model_path))
    result = start_scan(
        bench, plan, spec, root / "scan", {"bench": "sim", "scene": "concentric"}, progress=False
    )
    bench.close()
    assert result.state == "completed"
    return root / "scan"


def _read(path: Path) -> tuple[object, dict[str, list[tuple[int, object]]]]:
    """The file's summary, and each topic's decoded messages (log time ns, message) in
    file order (JSON ones as dicts)."""
    by_topic: dict[str, list[tuple[int, object]]] = defaultdict(list)
    with path.open("rb") as handle:
        reader = make_reader(handle, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            assert schema is not None
            if channel.message_encoding == "json":
                decoded: object = json.loads(message.data)
            else:
                decoded = DecoderFactory().decoder_for(channel.message_encoding, schema)(
                    message.data
                )
            by_topic[channel.topic].append((message.log_time, decoded))
    return summary, by_topic


def test_a_session_becomes_one_mcap_with_foxglove_schemas_that_the_mcap_library_reads_back(
    recorded, tmp_path
):
    out = tmp_path / "scan.mcap"
    result = export_mcap(recorded, out)
    assert result.left_out == []
    assert result.class_name == "tpu"  # the concentric scene's boundary_of
    summary, topics = _read(out)

    # every channel's schema is a Foxglove schema or a declared JSON schema
    for channel in summary.channels.values():  # type: ignore[attr-defined]
        schema = summary.schemas[channel.schema_id]  # type: ignore[attr-defined]
        if channel.message_encoding == "protobuf":
            assert schema.encoding == "protobuf" and schema.name.startswith("foxglove."), schema
        else:
            assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
            declared = json.loads(schema.data)
            assert declared["type"] == "object" and declared["required"], declared

    reader = SessionReader(recorded)
    try:
        probes = reader.probes()
        keyframes = reader.keyframes()
        predictions = sum(1 for p in probes if p["prediction"])
        assert len(probes) > 20 and predictions == len(probes) and keyframes

        # counts: one trace per probe; one result and sphere per probe and per
        # classification; one cloud and calibration per keyframe
        assert len(topics["/probe/trace"]) == len(probes)
        assert len(topics["/probe/result"]) == len(probes) + predictions
        assert len(topics["/scene/probes"]) == len(probes) + predictions
        assert len(topics["/stage/cloud"]) == len(topics["/camera/calibration"]) == len(keyframes)
        assert len(topics["/probe/force"]) >= 50 * len(probes)  # 100 Hz of ~1.3 s each
        counts = summary.statistics.channel_message_counts  # type: ignore[attr-defined]
        assert sum(counts.values()) == sum(len(v) for v in topics.values())

        # each trace whole: every stored sample, the same values
        for (_, message), probe in zip(topics["/probe/trace"], probes, strict=True):
            stored = reader.trace(probe["id"])
            assert message["probe_id"] == probe["id"]  # type: ignore[index]
            assert message["force_n"] == stored.force_n.tolist()  # type: ignore[index]
            assert message["tool_z_mm"] == stored.tool_z_mm.tolist()  # type: ignore[index]

        # both microphones: every stored sample, as 16-bit PCM
        for side, column in (("left", 0), ("right", 1)):
            pcm = np.concatenate(
                [np.frombuffer(m.data, dtype="<i2") for _, m in topics[f"/audio/{side}"]]  # type: ignore[attr-defined]
            )
            stored = np.concatenate(
                [reader.clip(p["id"]).samples[:, column] for p in probes]  # type: ignore[union-attr]
            )
            assert len(pcm) == len(stored)
            assert np.abs(pcm / 32767.0 - np.clip(stored, -1, 1)).max() <= 1.0 / 32767.0
            assert {m.sample_rate for _, m in topics[f"/audio/{side}"]} == {48000}  # type: ignore[attr-defined]

        # the cloud is the stored keyframe in the stage frame, to float32
        _, frame, transform = keyframes[0]
        k = frame.intrinsics
        points, pixels = deproject(frame.depth_mm, k.fx, k.fy, k.ppx, k.ppy)
        expected = (transform_points(transform, points) * 1e-3).astype(np.float32)
        colours = frame.color.reshape(-1, 3)[pixels]
        cloud = topics["/stage/cloud"][0][1]
        assert cloud.frame_id == "stage" and cloud.point_stride == 16  # type: ignore[attr-defined]
        record = np.dtype(
            {
                "names": [f.name for f in cloud.fields],  # type: ignore[attr-defined]
                "formats": ["<f4" if f.type == 7 else "u1" for f in cloud.fields],  # type: ignore[attr-defined]
                "offsets": [f.offset for f in cloud.fields],  # type: ignore[attr-defined]
                "itemsize": 16,
            }
        )
        decoded = np.frombuffer(cloud.data, dtype=record)  # type: ignore[attr-defined]
        xyz = np.column_stack([decoded["x"], decoded["y"], decoded["z"]])
        assert np.array_equal(xyz, expected)
        rgb = np.column_stack([decoded["red"], decoded["green"], decoded["blue"]])
        assert np.array_equal(rgb, colours)
    finally:
        reader.close()

    # the frames: the camera and the tool in the stage frame, in metres
    camera = topics["/tf/camera"][0][1].transforms[0]  # type: ignore[attr-defined]
    assert (camera.parent_frame_id, camera.child_frame_id) == ("stage", "camera")
    assert camera.translation.z == pytest.approx(transform[2, 3] * 1e-3)
    tool = topics["/tf/tool"][0][1].transforms[0]  # type: ignore[attr-defined]
    assert tool.child_frame_id == "tool"
    assert tool.translation.x == pytest.approx(probes[0]["x_mm"] * 1e-3)

    # the probes coloured by P(tpu) once classified, the plan's targets, the boundary
    last = topics["/scene/probes"][-1][1].entities[0]  # type: ignore[attr-defined]
    assert "P(tpu)" in last.texts[0].text and last.spheres[0].color.a == 1.0
    plan = [e for _, u in topics["/scene/plan"] for e in u.entities]  # type: ignore[attr-defined]
    assert any(e.id == "job 1 plan" and len(e.spheres) == len(probes) for e in plan)
    assert any(e.id == "job 1 boundary" and e.lines for e in plan)
    logs = [m.message for _, m in topics["/log"]]  # type: ignore[attr-defined]
    assert any("job 1" in line and "completed" in line for line in logs)

    # times rise message by message on every topic, on the bench's clock: the probes'
    # traces are as far apart as the bench's samples say, not as the (faster) wall clock
    for topic, messages in topics.items():
        times = [t for t, _ in messages]
        assert times == sorted(times), topic
    trace_times = [t for t, _ in topics["/probe/trace"]]
    ends = [m["time_s"][-1] for _, m in topics["/probe/trace"]]  # type: ignore[index]
    assert (trace_times[-1] - trace_times[0]) * 1e-9 == pytest.approx(ends[-1] - ends[0], abs=1e-6)


def test_rerun_ingests_the_cloud_as_points_and_the_frames_as_transforms(recorded, tmp_path):
    import rerun.chunk as rrc

    out = tmp_path / "scan.mcap"
    export_mcap(recorded, out)
    columns: dict[str, set[str]] = defaultdict(set)
    rows: dict[str, int] = defaultdict(int)
    for chunk in rrc.McapReader(out).stream():
        batch = chunk.to_record_batch()
        columns[chunk.entity_path].update(batch.schema.names)
        if "Points3D:positions" in batch.schema.names:
            positions = batch.column("Points3D:positions")
            rows[chunk.entity_path] += sum(len(v) for v in positions.to_pylist() if v)
    assert "Points3D:positions" in columns["/stage/cloud"]
    assert "Points3D:colors" in columns["/stage/cloud"]
    reader = SessionReader(recorded)
    try:
        _, frame, _ = reader.keyframes()[0]
    finally:
        reader.close()
    k = frame.intrinsics
    assert rows["/stage/cloud"] == len(deproject(frame.depth_mm, k.fx, k.fy, k.ppx, k.ppy)[0])
    for topic in ("/tf/camera", "/tf/tool"):
        assert {"Transform3D:translation", "Transform3D:quaternion"} <= columns[topic], topic


def _export_command(session: Path, out: Path) -> subprocess.CompletedProcess[str]:
    """``delineate export SESSION --to mcap --out OUT`` as a user runs it."""
    return subprocess.run(
        [EXE, "export", str(session), "--to", "mcap", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=ROOT,
    )


def _corrupt(session: Path) -> tuple[int, int, int]:
    """Damage one probe's trace, one classification's payload (not JSON) and another
    probe's event (JSON without its fields); the two probes' ids and the event's seq."""
    db = sqlite3.connect(session / "session.sqlite")
    try:
        probe_id = db.execute("SELECT id FROM probes ORDER BY id LIMIT 1 OFFSET 2").fetchone()[0]
        db.execute(
            "UPDATE blobs SET data = ? WHERE probe_id = ? AND name = 'trace'",
            (b"\x00not a trace", probe_id),
        )
        seq = db.execute(
            "SELECT seq FROM events WHERE kind = 'prediction' ORDER BY seq LIMIT 1 OFFSET 4"
        ).fetchone()[0]
        db.execute("UPDATE events SET payload = '{not json' WHERE seq = ?", (seq,))
        other = db.execute("SELECT id FROM probes ORDER BY id LIMIT 1 OFFSET 7").fetchone()[0]
        db.execute(
            "UPDATE events SET payload = '{\"index\": 7}' WHERE kind = 'probe' AND probe_id = ?",
            (other,),
        )
        db.commit()
    finally:
        db.close()
    return probe_id, other, seq


def test_a_damaged_session_exports_what_is_whole_and_says_what_it_left_out(recorded, tmp_path):
    session = tmp_path / "damaged"
    shutil.copytree(recorded, session)
    probe_id, other, seq = _corrupt(session)
    out = tmp_path / "out"
    done = _export_command(session, out)
    assert done.returncode == 0, done.stderr
    assert "Traceback" not in done.stderr
    assert "left out (3; the rest is in the file)" in done.stdout
    assert f"the force trace of probe {probe_id}" in done.stdout
    assert f"event {seq} (prediction)" in done.stdout
    assert "(probe): malformed (KeyError('x_mm'))" in done.stdout
    _, topics = _read(out / "damaged.mcap")
    reader = SessionReader(recorded)
    try:
        probes = reader.probes()
    finally:
        reader.close()
    traced = [m["probe_id"] for _, m in topics["/probe/trace"]]  # type: ignore[index]
    assert traced == [p["id"] for p in probes if p["id"] not in (probe_id, other)]
    # every other probe and classification is there (the malformed probe's event took
    # its classification with it: nothing says where that probe was)
    results = {(m["probe_id"], m["probabilities"] is None) for _, m in topics["/probe/result"]}  # type: ignore[index]
    assert len(topics["/probe/result"]) == 2 * len(probes) - 3 == len(results)
    assert all(pid != other for pid, _ in results)
    logs = [m.message for _, m in topics["/log"]]  # type: ignore[attr-defined]
    assert sum("left out of the export" in line for line in logs) == 3


def test_an_export_never_writes_over_a_file_and_says_when_the_session_was_still_recording(
    recorded, tmp_path
):
    out = tmp_path / "out"
    out.mkdir()
    taken = out / "scan.mcap"
    taken.write_bytes(b"someone's recording")
    done = _export_command(recorded, out)
    assert done.returncode == 2 and "--force replaces it" in done.stderr
    assert taken.read_bytes() == b"someone's recording"
    with pytest.raises(Exception, match="exist"):  # the writer itself refuses too
        export_mcap(recorded, taken)
    assert taken.read_bytes() == b"someone's recording"

    # a session another process is still writing: what is committed is exported
    live = tmp_path / "live"
    shutil.copytree(recorded, live)
    writer = Session.open(live)
    try:
        result = export_mcap(live, tmp_path / "live.mcap")
    finally:
        writer.close()
    assert any("still being written" in line for line in result.left_out)
    assert result.messages["/probe/trace"] > 20


def test_the_shipped_foxglove_layout_is_the_one_built_and_shows_the_exported_topics():
    from app.recording.export.foxglove_layout import session_layout
    from app.recording.export.mcap import TOPICS

    shipped = json.loads((ROOT / "docs" / "foxglove-layout.json").read_text())
    # regenerate: python -m app.recording.export.foxglove_layout
    assert shipped == json.loads(session_layout())

    def panels(node: dict) -> list[dict]:
        if node.get("type") == "panel":
            return [node]
        return [p for item in node.get("items", []) for p in panels(item["content"])]

    found = {p["panelType"]: p["config"] for p in panels(shipped["content"])}
    assert found["ThreeDee"]["followTf"] == "stage"
    shown = set(found["ThreeDee"]["topics"]) | {found["Table"]["topicPath"]}
    shown |= {s["value"].split(".")[0] for s in found["Plot"]["paths"]}
    shown |= {found["Audio"]["topic"], found["Log"]["topicToRender"]}
    assert shown <= set(TOPICS)


def test_a_session_with_nothing_recorded_is_refused_with_no_file_written(tmp_path):
    """As the CSV export does: a session that holds no probe, frame, plan or log line is
    said to be empty (exit 2), and no file of no channels is left behind."""
    empty = tmp_path / "empty"
    Session.create(empty, {"bench": "sim"}).close()
    out = tmp_path / "out"
    done = _export_command(empty, out)
    assert done.returncode == 2, done.stderr
    assert "has nothing to export" in done.stderr and "\n" not in done.stderr.strip()
    assert not out.exists() or not list(out.glob("*.mcap"))
