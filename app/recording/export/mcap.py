"""A session as one MCAP recording (Foxglove schemas), to replay in Foxglove or rerun.

Topics (frames: ``stage`` is the root, in metres as Foxglove expects; ``camera`` and
``tool`` are its children):

* ``/tf/camera``, ``/tf/tool`` (``foxglove.FrameTransforms``): stage ← camera from the
  session's calibration and each keyframe's pose; stage ← tool along every probe's
  descent (20 Hz).
* ``/camera/calibration`` (``foxglove.CameraCalibration``): each keyframe's intrinsics.
* ``/stage/cloud`` (``foxglove.PointCloud``): each keyframe deprojected into the stage
  frame, float32 x, y, z (m) and uint8 red, green, blue, alpha.
* ``/scene/plan`` (``foxglove.SceneUpdate``): each job's ROI or polyline and targets when
  it starts, its estimated boundary as its probes are classified.
* ``/scene/probes`` (``foxglove.SceneUpdate``): one sphere per probe, coloured by
  P(class of interest) as the console colours it, with its label.
* ``/probe/trace``, ``/probe/force``, ``/probe/result`` (JSON, with JSON schemas): each
  probe's whole trace; its force and displacement sample by sample (100 Hz, above the
  force chain's 42.2 Hz low-pass); its features, stop reason and classification.
* ``/audio/left``, ``/audio/right`` (``foxglove.RawAudio``, ``pcm-s16``, 0.1 s blocks).
* ``/log`` (``foxglove.Log``): job states (a failure as an error), and what the export
  left out.

Each topic's log times rise message by message. They follow the bench's own clock (the
probes' sample times), placed so the first probe ends at its wall time: the file
replays at the scan's pace even where the simulated bench ran faster than real time.
Events without a bench time (job states, classifications, keyframes) are placed by
their wall time between the probes around them.

A session that is damaged or still being written is exported as far as it can be read;
what was left out is returned (``McapExport.left_out``) and logged on ``/log``.

One module because every topic is written in one pass over the session's events in
time order, sharing its clock placement; split by topic, that pass would be split too.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from app.recording.export.files import keyframe_points_mm
from app.recording.replay import ScanReplay, focus_class_of, plan_of_job
from app.recording.session import SessionError, SessionReader, session_in_use
from hardware.interfaces import AudioClip, ProbeTrace

MM = 1e-3
FORCE_HZ = 100.0
"""Rate of the per-sample force messages, Hz (above the force chain's 42.2 Hz low-pass)."""
TOOL_HZ = 20.0
"""Rate of the tool's transforms during a descent, Hz (it moves under 1 mm/s then)."""
AUDIO_BLOCK_S = 0.1
PROBE_SPHERE_M = 1.0 * MM
TARGET_SPHERE_M = 0.6 * MM
OVERLAY_LIFT_M = 1.2 * MM
"""Outlines are drawn this far above the probed surface (as in the console)."""
BOUNDARY_EVERY = 10
"""The boundary is re-estimated after every this many classified probes (and at a job's
end)."""

CYAN = (0.0, 0.9, 1.0, 1.0)
MAGENTA = (1.0, 0.0, 0.85, 1.0)
YELLOW = (1.0, 0.92, 0.0, 1.0)
GREY = (0.6, 0.6, 0.6, 1.0)

TOPICS = (
    "/tf/camera",
    "/tf/tool",
    "/camera/calibration",
    "/stage/cloud",
    "/scene/plan",
    "/scene/probes",
    "/probe/trace",
    "/probe/force",
    "/probe/result",
    "/audio/left",
    "/audio/right",
    "/log",
)

_NUMBERS = {"type": "array", "items": {"type": "number"}}
TRACE_SCHEMA: dict[str, Any] = {
    "title": "delineate.ProbeTrace",
    "description": "One probe's guarded descent: every sample (time s on the bench clock, "
    "tool height mm in the stage frame, displacement mm since contact, force N).",
    "type": "object",
    "properties": {
        "probe_id": {"type": "integer"},
        "job_id": {"type": "integer"},
        "index": {"type": "integer"},
        "x_mm": {"type": "number"},
        "y_mm": {"type": "number"},
        "stop_reason": {"type": "string"},
        "contact_index": {"type": ["integer", "null"]},
        "time_s": _NUMBERS,
        "tool_z_mm": _NUMBERS,
        "displacement_mm": _NUMBERS,
        "force_n": _NUMBERS,
    },
    "required": ["probe_id", "job_id", "index", "time_s", "tool_z_mm", "force_n"],
}
FORCE_SCHEMA: dict[str, Any] = {
    "title": "delineate.ForceSample",
    "description": "The force on the tool (N, compressive positive) and its displacement "
    "since contact (mm, 0 before contact) during a probe.",
    "type": "object",
    "properties": {
        "probe_id": {"type": "integer"},
        "force_n": {"type": "number"},
        "displacement_mm": {"type": "number"},
        "tool_z_mm": {"type": "number"},
    },
    "required": ["probe_id", "force_n", "displacement_mm", "tool_z_mm"],
}
RESULT_SCHEMA: dict[str, Any] = {
    "title": "delineate.ProbeResult",
    "description": "A probe's place, how it stopped, its features and (once classified) "
    "the classifier's probabilities and predicted class.",
    "type": "object",
    "properties": {
        "probe_id": {"type": "integer"},
        "job_id": {"type": "integer"},
        "index": {"type": "integer"},
        "x_mm": {"type": "number"},
        "y_mm": {"type": "number"},
        "z_mm": {"type": "number"},
        "stop_reason": {"type": "string"},
        "features": {"type": "object", "additionalProperties": {"type": "number"}},
        "probabilities": {
            "type": ["object", "null"],
            "additionalProperties": {"type": "number"},
        },
        "predicted": {"type": ["string", "null"]},
    },
    "required": ["probe_id", "job_id", "index", "x_mm", "y_mm", "stop_reason"],
}


@dataclass
class McapExport:
    """What ``export_mcap`` wrote."""

    path: Path
    messages: Counter[str] = field(default_factory=Counter)
    """Messages written per topic."""
    left_out: list[str] = field(default_factory=list)
    """What could not be read and is not in the file, one line each."""
    class_name: str = ""
    """The class whose probability colours the probes and whose boundary is drawn."""


class BenchClock:
    """Wall time (``time.time()``, s) to log time (ns) along the bench's clock.

    ``anchors`` pairs each probe's event (wall s) with its trace's last sample (bench
    clock s). A bench time becomes ``bench + offset`` (the first anchor's wall minus
    bench time); a wall time goes through the anchors piecewise linearly, and before
    the first or after the last with the nearest one's offset.
    """

    def __init__(self, anchors: list[tuple[float, float]]) -> None:
        anchors = sorted(anchors)
        self.wall = np.array([a for a, _ in anchors], dtype=np.float64)
        bench = np.array([b for _, b in anchors], dtype=np.float64)
        self.bench = np.maximum.accumulate(bench) if len(bench) else bench
        self.offset_s = float(self.wall[0] - self.bench[0]) if len(anchors) else 0.0

    def of_bench(self, bench_s: float) -> int:
        """Log time (ns since the epoch) of a bench-clock time (s)."""
        return int(round((bench_s + self.offset_s) * 1e9))

    def of_wall(self, wall_s: float) -> int:
        """Log time (ns since the epoch) of a wall time (s)."""
        if len(self.wall) == 0:
            return int(round(wall_s * 1e9))
        if wall_s <= self.wall[0]:
            bench = self.bench[0] + (wall_s - self.wall[0])
        elif wall_s >= self.wall[-1]:
            bench = self.bench[-1] + (wall_s - self.wall[-1])
        else:
            bench = float(np.interp(wall_s, self.wall, self.bench))
        return self.of_bench(bench)


def export_mcap(
    session_dir: Path,
    path: Path,
    *,
    class_name: str | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> McapExport:
    """Write ``session_dir`` as one MCAP file at ``path`` (which must not exist).

    ``class_name``: the class of interest (default: the scene's ``boundary_of``, else
    the first class the classifier reported). ``progress(done, total)`` is called as the
    events are written. Raises ``SessionError`` when the session cannot be opened at all.
    """
    import foxglove

    reader = SessionReader(session_dir)
    try:
        return _Writer(reader, path, class_name, progress, foxglove.Context()).run()
    finally:
        reader.close()


class _Writer:
    def __init__(
        self,
        reader: SessionReader,
        path: Path,
        class_name: str | None,
        progress: Callable[[int, int], None] | None,
        context: Any,
    ) -> None:
        self.reader = reader
        self.path = path
        self.progress = progress
        self.context = context
        self.result = McapExport(path)
        self.requested_class = class_name
        self.traces: dict[int, ProbeTrace | None] = {}

    # -- reading -------------------------------------------------------------------------

    def _trace(self, probe_id: int) -> ProbeTrace | None:
        if probe_id not in self.traces:
            try:
                self.traces[probe_id] = self.reader.trace(probe_id)
            except Exception as error:  # a damaged blob: the rest is exported
                self.result.left_out.append(f"the force trace of probe {probe_id}: {error}")
                self.traces[probe_id] = None
        return self.traces[probe_id]

    def _clip(self, probe_id: int) -> AudioClip | None:
        try:
            return self.reader.clip(probe_id)
        except Exception as error:
            self.result.left_out.append(f"the audio of probe {probe_id}: {error}")
            return None

    def _z_of(self, event: dict[str, Any]) -> float:
        z = event["payload"].get("z_mm")
        if isinstance(z, int | float) and math.isfinite(z):
            return float(z)
        trace = self._trace(event["probe_id"])
        if trace is None or len(trace.tool_z_mm) == 0:
            return 0.0
        at = trace.contact_index if trace.contact_index is not None else -1
        return float(trace.tool_z_mm[at])

    # -- writing -------------------------------------------------------------------------

    def run(self) -> McapExport:
        import foxglove
        from foxglove import channels as ch

        reader, result = self.reader, self.result
        if session_in_use(reader.directory):
            result.left_out.append(
                "anything recorded after the export began: the session was still being written"
            )
        try:
            meta = reader.meta()
        except SessionError as error:
            result.left_out.append(f"the session's metadata (its calibration, its scene): {error}")
            meta = {}
        events = list(reader.events(skipped=result.left_out))
        try:
            jobs = {job["id"]: job for job in reader.jobs()}
        except SessionError as error:
            result.left_out.append(f"the job table: {error}")
            jobs = {}
        plans = {job_id: plan_of_job(job) for job_id, job in jobs.items()}
        probe_events = [e for e in events if e["kind"] == "probe" and e["probe_id"] is not None]
        anchors = []
        for event in probe_events:
            trace = self._trace(event["probe_id"])
            if trace is not None and len(trace.time_s):
                anchors.append((float(event["time_s"]), float(trace.time_s[-1])))
        clock = BenchClock(anchors)
        result.class_name = self.requested_class or _class_of_interest(meta, events)
        heights = _job_heights(events, self._z_of)

        ctx = self.context
        self.camera_tf = ch.FrameTransformsChannel("/tf/camera", context=ctx)
        self.tool_tf = ch.FrameTransformsChannel("/tf/tool", context=ctx)
        self.calibration = ch.CameraCalibrationChannel("/camera/calibration", context=ctx)
        self.cloud = ch.PointCloudChannel("/stage/cloud", context=ctx)
        self.plan_scene = ch.SceneUpdateChannel("/scene/plan", context=ctx)
        self.probe_scene = ch.SceneUpdateChannel("/scene/probes", context=ctx)
        self.trace_channel = foxglove.Channel(
            "/probe/trace", schema=TRACE_SCHEMA, message_encoding="json", context=ctx
        )
        self.force_channel = foxglove.Channel(
            "/probe/force", schema=FORCE_SCHEMA, message_encoding="json", context=ctx
        )
        self.result_channel = foxglove.Channel(
            "/probe/result", schema=RESULT_SCHEMA, message_encoding="json", context=ctx
        )
        self.audio = {
            "left": ch.RawAudioChannel("/audio/left", context=ctx),
            "right": ch.RawAudioChannel("/audio/right", context=ctx),
        }
        self.log_channel = ch.LogChannel("/log", context=ctx)

        replay = ScanReplay(jobs, plans, self._z_of)
        classified: Counter[int] = Counter()
        with foxglove.open_mcap(self.path, allow_overwrite=False, context=ctx):
            start = clock.of_wall(float(events[0]["time_s"])) if events else 0
            camera = meta.get("stage_from_camera")
            if camera is not None:
                self._camera_pose(np.asarray(camera, dtype=np.float64), start)
            for done, event in enumerate(events, start=1):
                try:
                    self._event(event, replay, clock, heights, classified)
                except (KeyError, TypeError, ValueError) as error:  # valid JSON, wrong fields
                    result.left_out.append(
                        f"event {event['seq']} ({event['kind']}): malformed ({error!r})"
                    )
                if self.progress is not None:
                    self.progress(done, len(events))
            end = clock.of_wall(float(events[-1]["time_s"])) if events else 0
            for job_id in classified:
                self._boundary(job_id, replay, heights, end)
            for line in result.left_out:
                self._log(f"left out of the export: {line}", "Warning", end)
        return result

    def _event(
        self,
        event: dict[str, Any],
        replay: ScanReplay,
        clock: BenchClock,
        heights: dict[int, float],
        classified: Counter[int],
    ) -> None:
        """Feed one stored event to the replay and write what it adds to the scene."""
        replay.feed(event)
        when = clock.of_wall(float(event["time_s"]))
        kind, job_id = event["kind"], event["job_id"]
        if kind == "job_state":
            self._job_state(event, replay, heights, when)
        elif kind == "probe":
            self._probe(event, replay, clock, when)
        elif kind == "prediction":
            self._probe_result(event["probe_id"], replay, when)
            self._probe_sphere(event["probe_id"], replay, when)
            if job_id is not None:
                classified[job_id] += 1
                if classified[job_id] % BOUNDARY_EVERY == 0:
                    self._boundary(job_id, replay, heights, when)
        elif kind == "keyframe":
            self._keyframe(int(event["payload"]["keyframe_id"]), when)

    def _count(self, topic: str, n: int = 1) -> None:
        self.result.messages[topic] += n

    def _log(self, message: str, level: str, when: int) -> None:
        from foxglove import messages as m

        self.log_channel.log(
            m.Log(
                timestamp=_stamp(when),
                level=getattr(m.LogLevel, level),
                message=message,
                name="delineate",
            ),
            log_time=when,
        )
        self._count("/log")

    def _job_state(
        self,
        event: dict[str, Any],
        replay: ScanReplay,
        heights: dict[int, float],
        when: int,
    ) -> None:
        payload, job_id = event["payload"], event["job_id"]
        state = str(payload.get("state", ""))
        message = str(payload.get("message", "") or "")
        job = replay.jobs.get(job_id, {})
        kind = job.get("spec", {}).get("kind", job.get("kind", "job")) if job else "job"
        text = f"job {job_id} ({kind}): {state}" + (f" — {message}" if message else "")
        level = "Error" if state == "failed" else "Warning" if state == "cancelled" else "Info"
        self._log(text, level, when)
        if state == "running" and job_id is not None:
            self._plan(job_id, replay, heights, when)

    def _plan(self, job_id: int, replay: ScanReplay, heights: dict[int, float], when: int) -> None:
        from foxglove import messages as m

        plan = replay.plans.get(job_id)
        if plan is None:
            return
        z = heights.get(job_id, 0.0) * MM + OVERLAY_LIFT_M
        lines = []
        roi = plan.params.get("roi_xy_mm")
        if roi:
            lines.append(_line(np.asarray(roi, dtype=np.float64), z, CYAN, loop=True))
        vertices = plan.params.get("vertices_xy_mm")
        if vertices:
            lines.append(_line(np.asarray(vertices, dtype=np.float64), z, CYAN, loop=False))
        spheres = [
            m.SpherePrimitive(
                pose=_pose(float(x) * MM, float(y) * MM, z),
                size=m.Vector3(x=TARGET_SPHERE_M, y=TARGET_SPHERE_M, z=TARGET_SPHERE_M),
                color=_color(MAGENTA),
            )
            for x, y in plan.targets
        ]
        entity = m.SceneEntity(
            timestamp=_stamp(when),
            frame_id="stage",
            id=f"job {job_id} plan",
            lines=lines,
            spheres=spheres,
            metadata=[m.KeyValuePair(key="plan", value=plan.kind)],
        )
        self.plan_scene.log(m.SceneUpdate(entities=[entity]), log_time=when)
        self._count("/scene/plan")

    def _boundary(
        self, job_id: int, replay: ScanReplay, heights: dict[int, float], when: int
    ) -> None:
        from foxglove import messages as m

        class_name = self.result.class_name
        if not class_name:
            return
        estimate = replay.state.probability_map(class_name, job_id)
        if estimate is None:
            return
        z = heights.get(job_id, 0.0) * MM + OVERLAY_LIFT_M
        lines = [
            _line(np.asarray(curve, dtype=np.float64)[:, :2], z, YELLOW, loop=False, px=4.0)
            for curve in estimate.boundary_mm
            if len(curve) >= 2
        ]
        entity = m.SceneEntity(
            timestamp=_stamp(when),
            frame_id="stage",
            id=f"job {job_id} boundary",
            lines=lines,
            metadata=[m.KeyValuePair(key="class", value=class_name)],
        )
        self.plan_scene.log(m.SceneUpdate(entities=[entity]), log_time=when)
        self._count("/scene/plan")

    def _probe(
        self, event: dict[str, Any], replay: ScanReplay, clock: BenchClock, when: int
    ) -> None:
        probe_id = int(event["probe_id"])
        trace = self._trace(probe_id)
        if trace is not None and len(trace.time_s):
            self._trace_messages(event, trace, clock)
            clip = self._clip(probe_id)
            if clip is not None:
                self._audio(clip, clock)
        self._probe_result(probe_id, replay, when)
        self._probe_sphere(probe_id, replay, when)

    def _trace_messages(self, event: dict[str, Any], trace: ProbeTrace, clock: BenchClock) -> None:
        from foxglove import messages as m

        probe_id = int(event["probe_id"])
        times = np.asarray(trace.time_s, dtype=np.float64)
        z = np.asarray(trace.tool_z_mm, dtype=np.float64)
        force = np.asarray(trace.force_n, dtype=np.float64)
        displacement = np.zeros_like(z)
        if trace.contact_index is not None and trace.contact_index < len(z):
            displacement = np.maximum(z[trace.contact_index] - z, 0.0)
            displacement[: trace.contact_index] = 0.0
        end = clock.of_bench(float(times[-1]))
        self.trace_channel.log(
            {
                "probe_id": probe_id,
                "job_id": int(event["job_id"]),
                "index": int(event["payload"]["index"]),
                "x_mm": float(trace.x_mm),
                "y_mm": float(trace.y_mm),
                "stop_reason": trace.stop_reason.value,
                "contact_index": trace.contact_index,
                "time_s": times.tolist(),
                "tool_z_mm": z.tolist(),
                "displacement_mm": displacement.tolist(),
                "force_n": force.tolist(),
            },
            log_time=end,
        )
        self._count("/probe/trace")
        force_at = _every(times, 1.0 / FORCE_HZ)
        for k in force_at:
            # written out here: a dict through json.dumps costs more than the rest
            self.force_channel.log(
                f'{{"probe_id":{probe_id},"force_n":{float(force[k])!r},'
                f'"displacement_mm":{float(displacement[k])!r},"tool_z_mm":{float(z[k])!r}}}',
                log_time=clock.of_bench(float(times[k])),
            )
        self._count("/probe/force", len(force_at))
        for k in _every(times, 1.0 / TOOL_HZ):
            at = clock.of_bench(float(times[k]))
            tool = m.FrameTransform(
                timestamp=_stamp(at),
                parent_frame_id="stage",
                child_frame_id="tool",
                translation=m.Vector3(x=trace.x_mm * MM, y=trace.y_mm * MM, z=float(z[k]) * MM),
                rotation=m.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0),
            )
            self.tool_tf.log(m.FrameTransforms(transforms=[tool]), log_time=at)
            self._count("/tf/tool")

    def _audio(self, clip: AudioClip, clock: BenchClock) -> None:
        from foxglove import messages as m

        samples = np.clip(np.asarray(clip.samples, dtype=np.float32), -1.0, 1.0)
        pcm = np.round(samples * np.float32(32767.0)).astype("<i2")
        block = max(1, int(round(clip.rate_hz * AUDIO_BLOCK_S)))
        for column, name in enumerate(("left", "right")):
            if column >= pcm.shape[1]:
                break
            channel = self.audio[name]
            mono = np.ascontiguousarray(pcm[:, column])
            for start in range(0, len(mono), block):
                at = clock.of_bench(clip.start_s + start / clip.rate_hz)
                channel.log(
                    m.RawAudio(
                        timestamp=_stamp(at),
                        data=mono[start : start + block].tobytes(),
                        format="pcm-s16",
                        sample_rate=int(round(clip.rate_hz)),
                        number_of_channels=1,
                    ),
                    log_time=at,
                )
                self._count(f"/audio/{name}")

    def _mark(self, probe_id: int, replay: ScanReplay) -> Any:
        for mark in reversed(replay.state.probes):
            if mark.probe_id == probe_id:
                return mark
        return None

    def _probe_result(self, probe_id: int, replay: ScanReplay, when: int) -> None:
        mark = self._mark(probe_id, replay)
        if mark is None:
            return
        self.result_channel.log(
            {
                "probe_id": probe_id,
                "job_id": mark.job_id,
                "index": mark.index,
                "x_mm": mark.x_mm,
                "y_mm": mark.y_mm,
                "z_mm": mark.z_mm,
                "stop_reason": mark.stop_reason,
                "features": {k: float(v) for k, v in mark.features.items()},
                "probabilities": mark.probabilities,
                "predicted": mark.predicted,
            },
            log_time=when,
        )
        self._count("/probe/result")

    def _probe_sphere(self, probe_id: int, replay: ScanReplay, when: int) -> None:
        from foxglove import messages as m

        from app.recording.probability_colours import probability_rgb

        mark = self._mark(probe_id, replay)
        if mark is None:
            return
        class_name = self.result.class_name
        p = (mark.probabilities or {}).get(class_name) if class_name else None
        if p is None:
            colour, label = GREY, f"#{mark.index} {mark.stop_reason}"
        else:
            r, g, b = (int(v) for v in probability_rgb([p])[0])
            colour = (r / 255.0, g / 255.0, b / 255.0, 1.0)
            label = f"#{mark.index} {mark.predicted} · P({class_name}) {p:.2f}"
        x, y, z = mark.x_mm * MM, mark.y_mm * MM, mark.z_mm * MM
        entity = m.SceneEntity(
            timestamp=_stamp(when),
            frame_id="stage",
            id=f"probe {probe_id}",
            spheres=[
                m.SpherePrimitive(
                    pose=_pose(x, y, z),
                    size=m.Vector3(x=PROBE_SPHERE_M, y=PROBE_SPHERE_M, z=PROBE_SPHERE_M),
                    color=_color(colour),
                )
            ],
            texts=[
                m.TextPrimitive(
                    pose=_pose(x, y, z + 1.5 * MM),
                    billboard=True,
                    font_size=11.0,
                    scale_invariant=True,
                    color=_color((1.0, 1.0, 1.0, 1.0)),
                    text=label,
                )
            ],
            metadata=[
                m.KeyValuePair(key="job", value=str(mark.job_id)),
                m.KeyValuePair(key="predicted", value=str(mark.predicted or "")),
            ],
        )
        self.probe_scene.log(m.SceneUpdate(entities=[entity]), log_time=when)
        self._count("/scene/probes")

    def _camera_pose(self, stage_from_camera: npt.NDArray[np.float64], when: int) -> None:
        from foxglove import messages as m

        translation, quaternion = _rigid_parts(stage_from_camera)
        camera = m.FrameTransform(
            timestamp=_stamp(when),
            parent_frame_id="stage",
            child_frame_id="camera",
            translation=m.Vector3(x=translation[0], y=translation[1], z=translation[2]),
            rotation=m.Quaternion(
                x=quaternion[0], y=quaternion[1], z=quaternion[2], w=quaternion[3]
            ),
        )
        self.camera_tf.log(m.FrameTransforms(transforms=[camera]), log_time=when)
        self._count("/tf/camera")

    def _keyframe(self, keyframe_id: int, when: int) -> None:
        from foxglove import messages as m

        try:
            frame, transform = self.reader.keyframe(keyframe_id)
        except Exception as error:
            self.result.left_out.append(f"keyframe {keyframe_id}: {error}")
            return
        self._camera_pose(np.asarray(transform, dtype=np.float64), when)
        k = frame.intrinsics
        self.calibration.log(
            m.CameraCalibration(
                timestamp=_stamp(when),
                frame_id="camera",
                width=int(k.width),
                height=int(k.height),
                distortion_model="plumb_bob",
                D=[float(c) for c in k.coeffs][:5],
                K=[k.fx, 0.0, k.ppx, 0.0, k.fy, k.ppy, 0.0, 0.0, 1.0],
                R=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                P=[k.fx, 0.0, k.ppx, 0.0, 0.0, k.fy, k.ppy, 0.0, 0.0, 0.0, 1.0, 0.0],
            ),
            log_time=when,
        )
        self._count("/camera/calibration")
        points_mm, colours = keyframe_points_mm(frame, transform)
        points_m = (points_mm * MM).astype(np.float32)
        self.cloud.log(_point_cloud(points_m, colours, when), log_time=when)
        self._count("/stage/cloud")


CLOUD_DTYPE = np.dtype(
    [
        ("x", "<f4"),
        ("y", "<f4"),
        ("z", "<f4"),
        ("red", "u1"),
        ("green", "u1"),
        ("blue", "u1"),
        ("alpha", "u1"),
    ]
)
"""One point of ``/stage/cloud`` as packed in its data (16 bytes)."""


def _point_cloud(points_m: np.ndarray, colours: np.ndarray, when: int) -> Any:
    from foxglove import messages as m

    packed = np.empty(len(points_m), dtype=CLOUD_DTYPE)
    for axis, name in enumerate("xyz"):
        packed[name] = points_m[:, axis]
    for channel, name in enumerate(("red", "green", "blue")):
        packed[name] = colours[:, channel]
    packed["alpha"] = 255
    f32, u8 = m.PackedElementFieldNumericType.Float32, m.PackedElementFieldNumericType.Uint8
    fields = [
        m.PackedElementField(name=name, offset=CLOUD_DTYPE.fields[name][1], type=kind)  # type: ignore[index]
        for name, kind in (
            ("x", f32),
            ("y", f32),
            ("z", f32),
            ("red", u8),
            ("green", u8),
            ("blue", u8),
            ("alpha", u8),
        )
    ]
    return m.PointCloud(
        timestamp=_stamp(when),
        frame_id="stage",
        pose=_pose(0.0, 0.0, 0.0),
        point_stride=CLOUD_DTYPE.itemsize,
        fields=fields,
        data=packed.tobytes(),
    )


def _class_of_interest(meta: dict[str, Any], events: list[dict[str, Any]]) -> str:
    """The scene's ``boundary_of`` if the classifier knew it, else the first class of the
    first classification ("" when nothing was classified)."""
    classes: list[str] = []
    for event in events:
        if event["kind"] == "prediction":
            classes = sorted(event["payload"].get("probabilities", {}))
            break
    if not classes:
        return ""
    wanted = focus_class_of(meta, ())
    if wanted in classes:
        return wanted
    return classes[0]


def _job_heights(
    events: list[dict[str, Any]], z_of: Callable[[dict[str, Any]], float]
) -> dict[int, float]:
    """Each job's highest probed surface, mm (where its outlines are drawn)."""
    heights: dict[int, float] = {}
    for event in events:
        if event["kind"] == "probe" and event["job_id"] is not None:
            z = z_of(event)
            job = int(event["job_id"])
            heights[job] = max(heights.get(job, -math.inf), z)
    return {job: z for job, z in heights.items() if math.isfinite(z)}


def _every(times: np.ndarray, period_s: float) -> list[int]:
    """Indices of the first sample at or after each ``period_s`` tick from the first
    sample's time, and the last sample (ascending, no repeats)."""
    if len(times) == 0:
        return []
    ticks = np.arange(float(times[0]), float(times[-1]), period_s)
    picked = np.unique(np.searchsorted(times, ticks))
    picked = picked[picked < len(times)]
    if len(picked) == 0 or picked[-1] != len(times) - 1:
        picked = np.append(picked, len(times) - 1)
    return picked.tolist()


def _rigid_parts(transform: npt.NDArray[np.float64]) -> tuple[list[float], list[float]]:
    """Translation (m) and rotation quaternion (x, y, z, w) of a 4x4 transform whose
    translation is in mm (a similarity's scale is divided out of the rotation)."""
    from scipy.spatial.transform import Rotation

    linear = transform[:3, :3]
    scale = float(np.cbrt(np.linalg.det(linear))) or 1.0
    quaternion = Rotation.from_matrix(linear / scale).as_quat()
    return [float(v) * MM for v in transform[:3, 3]], [float(v) for v in quaternion]


def _stamp(ns: int) -> Any:
    from foxglove import messages as m

    return m.Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


def _pose(x: float, y: float, z: float) -> Any:
    from foxglove import messages as m

    return m.Pose(
        position=m.Vector3(x=x, y=y, z=z), orientation=m.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
    )


def _color(rgba: tuple[float, float, float, float]) -> Any:
    from foxglove import messages as m

    return m.Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])


def _line(
    xy_mm: np.ndarray,
    z_m: float,
    rgba: tuple[float, float, float, float],
    *,
    loop: bool,
    px: float = 2.0,
) -> Any:
    from foxglove import messages as m

    kind = m.LinePrimitiveLineType.LineLoop if loop else m.LinePrimitiveLineType.LineStrip
    return m.LinePrimitive(
        type=kind,
        pose=_pose(0.0, 0.0, 0.0),
        thickness=px,
        scale_invariant=True,
        points=[m.Point3(x=float(x) * MM, y=float(y) * MM, z=z_m) for x, y in xy_mm[:, :2]],
        color=_color(rgba),
    )
